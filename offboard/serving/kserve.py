"""``offboard export-kserve``: a KServe v1beta1 InferenceService for the Triton runtime, protocol v2.

The InferenceService points KServe's Triton runtime (``kserve-tritonserver``) at a model
repository written by ``offboard export-triton`` and uploaded to ``--storage-uri``; the car's
client speaks gRPC, so the predictor exposes Triton's gRPC port as ``h2c`` (the port name Knative
routes HTTP/2 cleartext to). With ``--token-secret`` Triton refuses inference, health and
metadata calls without ``authorization: Bearer <token>`` (the token comes from a Kubernetes
Secret, never from the YAML).

Validation: the manifest is built as a plain dict and its structure checked here (kind, API
version, runtime, protocol, replicas, storage URI); then the kserve SDK's model classes
(``V1beta1InferenceService`` and every class under it, kubernetes' ``V1ObjectMeta`` etc.) are
built from it field by field and serialized back: a field the SDK does not know, or a value its
models refuse, fails the export. The SDK pins protobuf < 7 and the project's gRPC stubs need
>= 7.35, so it cannot be installed beside the project: it runs in its own venv
(``make kserve-venv``: ``.venv-kserve``, or ``UNILCD_KSERVE_PYTHON``), this module being
stdlib-only so that it runs there too (``python -m offboard.serving.kserve < isvc.json``). The
YAML is written by a small emitter (block style, every scalar JSON-quoted, which YAML reads
unchanged) and read back by its
own reader before the file is renamed into place, so the project needs no YAML package.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from offboard.serving.export_common import ExportError

API_VERSION = "serving.kserve.io/v1beta1"
KIND = "InferenceService"
RUNTIME = "kserve-tritonserver"
MODEL_FORMAT = "triton"
PROTOCOL = "v2"
GRPC_PORT = 9000  # kserve-tritonserver's --grpc-port
STORAGE_SCHEMES = ("gs", "s3", "pvc", "http", "https", "hdfs", "webhdfs", "oci", "hf", "azure")
TOKEN_ENV = "UNILCD_CLOUD_TOKEN"
_DNS_LABEL = re.compile(r"^[a-z]([-a-z0-9]{0,61}[a-z0-9])?$")


def build_inference_service(storage_uri: str, *, name: str = "unilcd-cloud",
                            namespace: str | None = None, gpu: bool = False,
                            min_replicas: int = 1, max_replicas: int = 1,
                            token_secret: str | None = None) -> dict[str, Any]:
    """The InferenceService as a dict (checked by check_inference_service)."""
    model: dict[str, Any] = {
        "modelFormat": {"name": MODEL_FORMAT},
        "runtime": RUNTIME,
        "protocolVersion": PROTOCOL,
        "storageUri": storage_uri,
        "ports": [{"name": "h2c", "protocol": "TCP", "containerPort": GRPC_PORT}],
        "resources": _resources(gpu),
    }
    if token_secret:
        model["env"] = [{"name": TOKEN_ENV, "valueFrom": {
            "secretKeyRef": {"name": token_secret, "key": "token"}}}]
        # Kubernetes expands $(VAR) in args from the container's env
        model["args"] = [f"--grpc-restricted-protocol=inference,health,metadata:"
                         f"authorization=Bearer $({TOKEN_ENV})"]
    metadata: dict[str, Any] = {"name": name, "labels": {"app.kubernetes.io/part-of": "unilcd-rc"}}
    if namespace:
        metadata["namespace"] = namespace
    isvc = {"apiVersion": API_VERSION, "kind": KIND, "metadata": metadata,
            "spec": {"predictor": {"minReplicas": min_replicas, "maxReplicas": max_replicas,
                                   "model": model}}}
    check_inference_service(isvc)
    return isvc


def _resources(gpu: bool) -> dict[str, Any]:
    limits: dict[str, str] = {"cpu": "2", "memory": "2Gi"}
    if gpu:
        limits["nvidia.com/gpu"] = "1"
    return {"requests": {"cpu": "1", "memory": "1Gi"}, "limits": limits}


def check_inference_service(isvc: dict[str, Any]) -> None:
    """The structure the car and KServe's Triton runtime need (ExportError naming the problem)."""
    problems = []
    if isvc.get("apiVersion") != API_VERSION or isvc.get("kind") != KIND:
        problems.append(f"apiVersion/kind must be {API_VERSION}/{KIND}")
    name = isvc.get("metadata", {}).get("name", "")
    if not _DNS_LABEL.match(name):
        problems.append(f"metadata.name {name!r} is not a DNS-1035 label (lower case letters, "
                        "digits and '-', starting with a letter, at most 63)")
    predictor = isvc.get("spec", {}).get("predictor", {})
    model = predictor.get("model", {})
    if model.get("modelFormat", {}).get("name") != MODEL_FORMAT or model.get("runtime") != RUNTIME:
        problems.append(f"the predictor must use modelFormat {MODEL_FORMAT} on {RUNTIME}")
    if model.get("protocolVersion") != PROTOCOL:
        problems.append(f"protocolVersion must be {PROTOCOL}")
    lo, hi = predictor.get("minReplicas"), predictor.get("maxReplicas")
    if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo <= hi and hi >= 1):
        problems.append(f"replicas need 0 <= min ({lo}) <= max ({hi}) and max >= 1")
    uri = model.get("storageUri", "")
    scheme = uri.split("://", 1)[0] if "://" in uri else ""
    if scheme not in STORAGE_SCHEMES or not uri.split("://", 1)[1].strip("/"):
        problems.append(f"storage URI {uri!r} must be SCHEME://PATH with a scheme KServe's "
                        f"storage initializer reads: {', '.join(STORAGE_SCHEMES)}")
    if problems:
        raise ExportError("InferenceService: " + "; ".join(problems))


REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_KSERVE_VENV = REPO_ROOT / ".venv-kserve"


def kserve_python() -> Path | None:
    """A Python with the kserve SDK beside the project's (``UNILCD_KSERVE_PYTHON``, else
    ``.venv-kserve``): the SDK pins protobuf < 7, the project's stubs need >= 7.35, so it cannot
    share the project's environment."""
    explicit = os.environ.get("UNILCD_KSERVE_PYTHON")
    candidate = Path(explicit) if explicit else DEFAULT_KSERVE_VENV / "bin" / "python"
    return candidate if candidate.is_file() else None


def validate_with_sdk(isvc: dict[str, Any]) -> str | None:
    """Round-trip through the kserve SDK's models, here if it imports, else in kserve_python();
    returns where it ran ("in-process" or that Python's path), None when no SDK is found."""
    try:
        import kserve  # noqa: F401
    except ImportError:
        return _validate_in(kserve_python(), isvc)
    _validate_in_process(isvc)
    return "in-process"


def _validate_in(python: Path | None, isvc: dict[str, Any]) -> str | None:
    if python is None:
        return None
    run = subprocess.run([str(python), "-m", "offboard.serving.kserve"],
                         input=json.dumps(isvc), capture_output=True, text=True, timeout=120,
                         cwd=REPO_ROOT, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    if run.returncode != 0:
        lines = (run.stdout + run.stderr).strip().splitlines()
        raise ExportError(lines[-1] if lines else f"{python}: kserve check failed")
    return str(python)


def _validate_in_process(isvc: dict[str, Any]) -> None:
    """Build V1beta1InferenceService (and every model class under it) from the dict, field by
    field: an unknown field or a value the SDK's models refuse fails; then serialize it back and
    require the same dict."""
    from kserve import ApiClient

    try:
        obj = _sdk_object("V1beta1InferenceService", isvc, "InferenceService")
    except (ValueError, TypeError) as e:
        raise ExportError(f"the kserve SDK refuses the InferenceService: {e}") from None
    back = _without_empty_defaults(ApiClient().sanitize_for_serialization(obj), isvc)
    if back != isvc:
        raise ExportError("the kserve SDK's V1beta1InferenceService does not hold every field: "
                          f"got back {json.dumps(back)}")


def _without_empty_defaults(back: Any, sent: Any) -> Any:
    """``back`` less the empty values the SDK fills in for fields not sent (a model's name "")."""
    if isinstance(back, dict) and isinstance(sent, dict):
        return {k: _without_empty_defaults(v, sent.get(k)) for k, v in back.items()
                if k in sent or v not in ("", None, [], {})}
    if isinstance(back, list) and isinstance(sent, list) and len(back) == len(sent):
        return [_without_empty_defaults(b, s) for b, s in zip(back, sent, strict=True)]
    return back


_SCALARS = {"str": str, "int": int, "bool": bool, "float": (int, float), "object": object}


def _sdk_object(type_name: str, data: Any, where: str) -> Any:
    """``data`` as the SDK's ``type_name`` (kserve's models, or the kubernetes client's)."""
    import kserve.models
    import kubernetes.client.models

    lowered = type_name.lower()  # the two generators write list[X] / List[X], dict(k, v) / Dict[k, v]
    if lowered.startswith("list["):
        if not isinstance(data, list):
            raise TypeError(f"{where} must be a list")
        return [_sdk_object(type_name[5:-1], v, f"{where}[{i}]") for i, v in enumerate(data)]
    if lowered.startswith(("dict(", "dict[")):
        if not isinstance(data, dict):
            raise TypeError(f"{where} must be a mapping")
        inner = type_name[type_name.index(",") + 1:-1].strip()
        return {k: _sdk_object(inner, v, f"{where}.{k}") for k, v in data.items()}
    if type_name in _SCALARS:
        if not isinstance(data, _SCALARS[type_name]) or (type_name == "int"
                                                         and isinstance(data, bool)):
            raise TypeError(f"{where} must be {type_name}, got {data!r}")
        return data
    cls = getattr(kserve.models, type_name, None) or getattr(kubernetes.client.models, type_name)
    if not isinstance(data, dict):
        raise TypeError(f"{where} must be a mapping ({type_name})")
    by_json = {v: k for k, v in cls.attribute_map.items()}
    unknown = sorted(set(data) - set(by_json))
    if unknown:
        raise ValueError(f"{where}: {type_name} has no field(s) {unknown}")
    return cls(**{by_json[k]: _sdk_object(cls.openapi_types[by_json[k]], v, f"{where}.{k}")
                  for k, v in data.items()})


# -- YAML: block style, JSON scalars --------------------------------------------------------

_PLAIN_KEY = re.compile(r"^[A-Za-z0-9_./-]+$")


def dump_yaml(obj: Any) -> str:
    """YAML for dicts, lists and JSON scalars; strings are double-quoted JSON (valid YAML)."""
    return "".join(_emit(obj, 0)) if isinstance(obj, dict | list) else json.dumps(obj) + "\n"


def _key(k: str) -> str:
    return k if _PLAIN_KEY.match(k) else json.dumps(k)


def _emit(obj: Any, indent: int) -> list[str]:
    pad = " " * indent
    lines = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, dict | list) and v:
                lines.append(f"{pad}{_key(str(k))}:\n")
                lines += _emit(v, indent + 2)
            else:
                lines.append(f"{pad}{_key(str(k))}: {json.dumps(v)}\n")
    else:
        for v in obj:
            if isinstance(v, dict | list) and v:
                nested = _emit(v, indent + 2)
                lines.append(f"{pad}- {nested[0].lstrip()}")
                lines += nested[1:]
            else:
                lines.append(f"{pad}- {json.dumps(v)}\n")
    return lines


def load_yaml(text: str) -> Any:
    """Read what dump_yaml writes (not general YAML); ValueError on anything else."""
    lines = [(len(s) - len(s.lstrip(" ")), s.strip()) for s in text.splitlines() if s.strip()]
    value, end = _parse(lines, 0, lines[0][0] if lines else 0)
    if end != len(lines):
        raise ValueError(f"unexpected line {end + 1}: {lines[end][1]!r}")
    return value


def _parse(lines: list[tuple[int, str]], i: int, indent: int) -> tuple[Any, int]:
    if lines[i][1].startswith("- "):
        out: list[Any] = []
        while i < len(lines) and lines[i][0] == indent and lines[i][1].startswith("- "):
            rest = lines[i][1][2:]
            if rest.startswith("- ") or _is_key_line(rest):  # a list or mapping starts here
                lines[i] = (indent + 2, rest)
                value, i = _parse(lines, i, indent + 2)
            else:
                value, i = json.loads(rest), i + 1
            out.append(value)
        return out, i
    result: dict[str, Any] = {}
    while i < len(lines) and lines[i][0] == indent and not lines[i][1].startswith("- "):
        key, _, rest = _split_key(lines[i][1])
        if rest:
            result[key], i = json.loads(rest), i + 1
        elif i + 1 < len(lines) and lines[i + 1][0] > indent:
            result[key], i = _parse(lines, i + 1, lines[i + 1][0])
        else:
            raise ValueError(f"key {key!r} has no value")
    return result, i


def _is_key_line(s: str) -> bool:
    try:
        _split_key(s)
    except ValueError:
        return False
    return True


def _split_key(s: str) -> tuple[str, str, str]:
    if s.startswith('"'):
        key, pos = json.JSONDecoder().raw_decode(s)
        if s[pos:pos + 1] != ":":
            raise ValueError(f"not a key: {s!r}")
        return key, ":", s[pos + 1:].strip()
    key, sep, rest = s.partition(":")
    if not sep or not _PLAIN_KEY.match(key) or (rest and not rest.startswith(" ")):
        raise ValueError(f"not a key: {s!r}")
    return key, sep, rest.strip()


def write_yaml_atomically(obj: Any, out: str | Path) -> Path:
    """Write ``obj`` as YAML to ``out``, checking it reads back equal, via a temp file + rename."""
    out = Path(out)
    text = dump_yaml(obj)
    if load_yaml(text) != obj:
        raise ExportError("internal error: the YAML does not read back as written")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


def _main() -> int:
    """``python -m offboard.serving.kserve < isvc.json``: validate with this Python's SDK."""
    try:
        _validate_in_process(json.loads(sys.stdin.read()))
    except ExportError as e:
        print(e)
        return 1
    print("ok")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
