"""python -m offboard serve / bench / metrics: help, clear one-line errors, JSON results."""

from __future__ import annotations

import json
import os

import pytest

from offboard.cli import main
from offboard.serving.bench import RESULT_KEYS


@pytest.mark.parametrize("argv", [["--help"], ["serve", "--help"], ["bench", "--help"],
                                  ["metrics", "--help"]])
def test_every_command_has_help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    assert "usage:" in capsys.readouterr().out


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


@pytest.mark.parametrize("argv,words", [
    (["serve", "--models", "/nonexistent/bundle"], "does not exist"),
    (["serve", "--token-file", "/nonexistent/token"], "token file"),
    (["serve", "--tls-cert", "/x.crt"], "both --tls-cert and --tls-key"),
    (["bench", "--address", "127.0.0.1:1", "--max-batch", "4"], "cannot be used with --address"),
    (["metrics", "--address", "127.0.0.1:1", "--timeout", "0.3"], "127.0.0.1:1"),
])
def test_user_errors_are_one_clear_line(argv, words, capsys, bundle_dir):
    if argv[0] == "serve" and "--models" not in argv:
        argv = [*argv, "--models", str(bundle_dir)]
    assert main(argv) == 2
    line = one_line_error(capsys)
    assert line.startswith("error: ") and words in line


def test_bad_arguments_are_refused_by_argparse(capsys):
    with pytest.raises(SystemExit) as e:
        main(["serve", "--port", "99999"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "port 99999 is not in 0..65535" in err and "Traceback" not in err


def test_unreadable_tls_files(capsys, bundle_dir, tmp_path):
    cert = tmp_path / "server.crt"
    cert.write_text("not a certificate")
    assert main(["serve", "--models", str(bundle_dir), "--port", "0", "--tls-cert", str(cert),
                 "--tls-key", str(tmp_path / "missing.key")]) == 2
    assert "cannot read TLS key" in one_line_error(capsys)


def test_metrics_and_bench_against_a_running_server(serve, capsys):
    server = serve()
    assert main(["bench", "--cars", "2", "--rate", "50", "--seconds", "1", "--warmup", "0.2",
                 "--address", server.address, "--json", "--no-progress"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert tuple(result) == RESULT_KEYS
    assert result["errors"] == 0 and result["rejected"] == 0
    assert 60 <= result["throughput_rps"] <= 140  # 2 cars x 50 Hz
    assert result["p50_ms"] > 0 and result["p99_ms"] >= result["p50_ms"]
    assert result["client_cpu_ms_per_reply"] > 0  # the cars cost CPU; no server was started
    assert result["mean_batch"] >= 1
    assert main(["metrics", "--address", server.address, "--json"]) == 0
    snap = json.loads(capsys.readouterr().out)
    assert snap["ok"] >= 60 and snap["server"]["address"] == server.address
    assert main(["metrics", "--address", server.address]) == 0
    assert "mean batch" in capsys.readouterr().out


def test_bench_starts_its_own_server(bundle_dir, capsys):
    assert main(["bench", "--cars", "1", "--rate", "40", "--seconds", "1", "--warmup", "0.2",
                 "--models", str(bundle_dir), "--max-batch", "4", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "1 car(s) at 40.0 Hz" in out and "errors 0" in out


def test_bench_clients_closed_loop_is_rate_zero(bundle_dir, capsys):
    assert main(["bench", "--clients", "2", "--closed-loop", "--seconds", "1", "--warmup", "0.2",
                 "--models", str(bundle_dir), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "2 car(s) at max Hz" in out and "errors 0" in out


@pytest.mark.parametrize("argv,words", [
    (["bench", "--server", "mlserver"], "the kind is offboard or triton"),
    (["bench", "--server", "triton:127.0.0.1:1", "--address", "127.0.0.1:2"], "two servers"),
    (["bench", "--server", "triton", "--threads", "2"], "UNILCD_ORT_THREADS"),
    (["bench", "--server", "triton:127.0.0.1:1", "--max-batch", "4"],
     "cannot be used with --address"),
])
def test_bench_server_choice_errors(argv, words, capsys):
    assert main(argv) == 2
    line = one_line_error(capsys)
    assert words in line, line


def test_triton_metrics_reads_prometheus_counters():
    """bench's mean batch for Triton: inferences / executions per model, from its metrics port."""
    import http.server
    import threading

    from offboard.serving.bench import _mean_batch, triton_metrics

    pages = iter([
        '# HELP nv_inference_count x\nnv_inference_count{model="cloud_head",version="1"} 10\n'
        'nv_inference_exec_count{model="cloud_head",version="1"} 10\n'
        'nv_inference_count{model="cloud_raw",version="1"} 3\n',
        'nv_inference_count{model="cloud_head",version="1"} 130\n'
        'nv_inference_exec_count{model="cloud_head",version="1"} 50\n'])

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            body = next(pages).encode()
            self.send_response(200)
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    httpd = http.server.HTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        start, end = triton_metrics(httpd.server_port), triton_metrics(httpd.server_port)
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert start["models"]["cloud_raw"] == {"rows": 3.0}
    assert _mean_batch(start, end, "cloud_head") == 3.0  # 120 rows in 40 executions
    assert triton_metrics(httpd.server_port, timeout_s=0.5) is None  # closed: no metrics


def test_process_tree_cpu_counts_the_children():
    """A child that burns 0.3 s of CPU (its own clock, not the wall's) shows in this process's
    tree while it lives."""
    import subprocess
    import sys

    from offboard.serving.bench import process_tree_cpu_s

    burn = ("import sys, time\n"
            "t = time.process_time()\n"
            "while time.process_time() - t < 0.3: pass\n"
            "print('done', flush=True)\n"
            "sys.stdin.read()\n")
    before = process_tree_cpu_s(os.getpid())
    child = subprocess.Popen([sys.executable, "-c", burn], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "done"
        after = process_tree_cpu_s(os.getpid())
    finally:
        child.communicate("")
    assert after - before >= 0.25
    assert process_tree_cpu_s(2**22 + 12345) is None  # no such process


def test_cpu_per_reply_counts_only_the_replies_between_the_samples():
    from offboard.serving.bench import _CarResult, _cpu_ms_per_reply

    cars = [_CarResult(replied_at=[0.5, 1.5, 2.5, 3.5]), _CarResult(replied_at=[1.1, 2.9, 9.0])]
    # 4 replies in (1, 3]; 0.2 CPU seconds between the samples -> 50 ms per reply
    assert _cpu_ms_per_reply({"start": (1.0, 10.0), "end": (3.0, 10.2)}, cars) == 50.0
    assert _cpu_ms_per_reply({"start": (4.0, 10.0), "end": (5.0, 10.2)}, cars) is None
    assert _cpu_ms_per_reply({"start": (1.0, None), "end": (3.0, 10.2)}, cars) is None
    assert _cpu_ms_per_reply({"end": (3.0, 10.2)}, cars) is None
