"""The fleet commands: ``export-triton`` and ``export-kserve`` (registered by offboard/cli.py)."""

from __future__ import annotations

import argparse
import json

from offboard.errors import CommandError


def register(subparsers: argparse._SubParsersAction) -> None:
    _register_triton(subparsers)
    _register_kserve(subparsers)


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def _register_triton(subparsers) -> None:
    from offboard.serving import triton

    p = subparsers.add_parser(
        "export-triton", help="write a Triton model repository serving the bundle's cloud models",
        description="Write a Triton Inference Server model repository from a model bundle: the "
                    "models, tensors, dtypes and dims of `offboard serve` (FP16 inputs as the "
                    "car sends them), version 1/model.onnx, config.pbtxt with dynamic batching "
                    "(checked with Triton's ModelConfig protobuf), and unilcd_export.json with "
                    "the bundle's sha256. See docs/fleet.md.")
    p.add_argument("--models", default=None, metavar="DIR",
                   help="model bundle folder (default: models/default)")
    p.add_argument("--out", required=True, metavar="REPO", help="repository folder to create")
    p.add_argument("--backend", default="onnxruntime",
                   help="onnxruntime (platform onnxruntime_onnx, default) or python (a model.py "
                        "running the same ONNX under onnxruntime)")
    p.add_argument("--max-batch", type=_int, default=triton.DEFAULT_MAX_BATCH,
                   help=f"max_batch_size (default {triton.DEFAULT_MAX_BATCH}, as serve)")
    p.add_argument("--queue-delay-us", type=_int, default=triton.DEFAULT_QUEUE_DELAY_US,
                   help="dynamic batching max_queue_delay_microseconds (default 0, as serve's "
                        "--max-delay-ms 0)")
    p.add_argument("--max-queue", type=_int, default=triton.DEFAULT_MAX_QUEUE,
                   help=f"queued requests before REJECT (default {triton.DEFAULT_MAX_QUEUE})")
    p.add_argument("--instances", type=_int, default=1,
                   help="instance_group count: model instances (default 1)")
    p.add_argument("--gpu", action="store_true", help="instance_group KIND_GPU (default KIND_CPU)")
    p.add_argument("--json", action="store_true", help="print what was written as one JSON object")
    p.set_defaults(func=_export_triton)


def _export_triton(args: argparse.Namespace) -> int:
    from offboard.serving.bench import default_models_dir
    from offboard.serving.triton import ExportError, TritonOptions, export_triton

    options = TritonOptions(backend=args.backend, max_batch=args.max_batch,
                            queue_delay_us=args.queue_delay_us, max_queue=args.max_queue,
                            instances=args.instances, gpu=args.gpu)
    try:
        result = export_triton(args.models or default_models_dir(), args.out, options)
    except ExportError as e:
        raise CommandError(str(e)) from None
    if args.json:
        print(json.dumps({"repo": str(result.repo), **result.provenance}))
    else:
        for name, m in result.models.items():
            print(f"{result.repo}/{name}: {options.backend}, max batch {options.max_batch}, "
                  f"inputs {m['inputs']} FP16, sha256 of {m['source']} {m['source_sha256'][:12]}")
    return 0


def _register_kserve(subparsers) -> None:
    p = subparsers.add_parser(
        "export-kserve", help="write a KServe InferenceService (Triton runtime, protocol v2)",
        description="Write a KServe v1beta1 InferenceService YAML that serves a repository from "
                    "`offboard export-triton`, uploaded to --storage-uri, on KServe's Triton "
                    "runtime over gRPC (protocol v2). Validated with the kserve SDK's models "
                    "when it is installed (pip install 'unilcd-rc[kserve]'). See docs/fleet.md.")
    p.add_argument("--models", default=None, metavar="DIR",
                   help="model bundle folder, checked to have a cloud head (default: "
                        "models/default)")
    p.add_argument("--storage-uri", required=True, metavar="URI",
                   help="where the exported Triton repository is, e.g. s3://bucket/unilcd/repo")
    p.add_argument("--out", required=True, metavar="FILE", help="YAML file to write")
    p.add_argument("--name", default="unilcd-cloud", help="InferenceService name")
    p.add_argument("--namespace", default=None, help="Kubernetes namespace (default: kubectl's)")
    p.add_argument("--gpu", action="store_true", help="request one nvidia.com/gpu per replica")
    p.add_argument("--min-replicas", type=_int, default=1, help="default 1")
    p.add_argument("--max-replicas", type=_int, default=None, help="default: --min-replicas")
    p.add_argument("--token-secret", default=None, metavar="SECRET",
                   help="Kubernetes Secret with key 'token': Triton then requires "
                        "'authorization: Bearer <token>' (as serve --token-file)")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON too")
    p.set_defaults(func=_export_kserve)


def _export_kserve(args: argparse.Namespace) -> int:
    from offboard.serving.bench import default_models_dir
    from offboard.serving.kserve import (
        build_inference_service,
        validate_with_sdk,
        write_yaml_atomically,
    )
    from offboard.serving.triton import ExportError, served_specs
    from onboard.bundle import load_bundle

    max_replicas = args.max_replicas if args.max_replicas is not None else max(1, args.min_replicas)
    try:
        served_specs(load_bundle(args.models or default_models_dir()))
        isvc = build_inference_service(args.storage_uri, name=args.name,
                                       namespace=args.namespace, gpu=args.gpu,
                                       min_replicas=args.min_replicas, max_replicas=max_replicas,
                                       token_secret=args.token_secret)
        sdk = validate_with_sdk(isvc)
        out = write_yaml_atomically(isvc, args.out)
    except ExportError as e:
        raise CommandError(str(e)) from None
    if args.json:
        print(json.dumps({"out": str(out), "kserve_sdk": sdk, "manifest": isvc}))
    else:
        how = (f"validated with the kserve SDK ({sdk})" if sdk else
               "structure checked; `make kserve-venv` adds the kserve SDK's validation")
        print(f"wrote {out} ({how}); kubectl apply -f {out}")
    return 0

