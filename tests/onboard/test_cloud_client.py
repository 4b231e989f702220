"""The car's cloud client: submit/poll, blocking infer, staleness, deadlines, breaker, reconnect."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from offboard.serving.server import load_models
from offboard.serving.synthetic import make_synthetic_bundle
from offboard.serving.tls import make_self_signed
from onboard.cloud.client import CircuitBreaker, CloudClient
from onboard.cloud.link import LockstepCloud
from onboard.cloud.netem import NetworkEmulator
from onboard.cloud.tokens import read_tokens
from tests.offboard.serving.helpers import start_server

EMB = np.random.default_rng(0).uniform(-1, 1, (1, 24, 24)).astype(np.float32)
GOAL = np.array([0.3, -0.2], np.float32)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return load_models(make_synthetic_bundle(tmp_path_factory.mktemp("bundle"),
                                             include_raw=False))


@pytest.fixture
def servers(models):
    started = []

    def start(**kw):
        s = start_server(models, **kw)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop(grace=0)


@pytest.fixture
def clients():
    made = []

    def make(*args, **kw):
        c = CloudClient(*args, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def expected(models, x=EMB, goal=GOAL):
    x16 = np.asarray(x, np.float16).astype(np.float32)[None]
    g16 = np.asarray(goal, np.float16).astype(np.float32)[None]
    return models["cloud_head"].run({"embedding": x16, "goal": g16})["action"][0]


def wait_for(predicate, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.005)
    return predicate()


def test_submit_and_poll_returns_the_action_and_counts_bytes(servers, clients, models):
    server = servers()
    c = clients(server.address)
    assert c.poll() is None
    seq = c.submit(EMB, GOAL, deadline_s=2.0)
    reply = wait_for(c.poll)
    assert reply is not None and reply.seq == seq
    np.testing.assert_allclose(reply.action, expected(models), atol=1e-5)
    assert 0 < reply.rtt < 2.0 and reply.recv_t >= reply.sent_t
    assert c.poll() is None  # delivered once
    s = c.stats
    assert s.payload_bytes_sent == 24 * 24 * 2 + 2 * 2  # FP16 embedding + goal
    assert s.bytes_sent == reply.bytes_sent == c.last_request_bytes > s.payload_bytes_sent
    assert (s.sent, s.replies, s.delivered, s.failed) == (1, 1, 1, 0)


def test_fp32_option_and_blocking_infer(servers, clients, models):
    server = servers()
    c = clients(server.address, fp16=False)
    reply = c.infer(EMB, GOAL, timeout_s=2.0)
    assert reply is not None
    x = models["cloud_head"].run({"embedding": EMB[None], "goal": GOAL[None]})["action"][0]
    np.testing.assert_allclose(reply.action, x, atol=1e-6)
    assert c.stats.payload_bytes_sent == 24 * 24 * 4 + 2 * 4


def test_a_reply_older_than_the_newest_request_is_dropped(servers, clients):
    server = servers(slow_s=0.15, max_batch=1)
    c = clients(server.address, cancel_superseded=False)
    c.submit(EMB, GOAL, deadline_s=3.0)
    time.sleep(0.03)  # the first is running when the second arrives
    newest = c.submit(EMB, GOAL, deadline_s=3.0)
    assert wait_for(lambda: c.stats.replies >= 1)
    assert c.poll() is None and c.stats.stale == 1  # the first reply is stale; B is 0.15 s away
    reply = wait_for(c.poll)
    assert reply is not None and reply.seq == newest
    assert c.stats.stale == 1 and c.stats.delivered == 1


def test_a_newer_request_cancels_the_queued_older_one(servers, clients):
    server = servers(slow_s=0.2, max_batch=1)
    c = clients(server.address)
    c.submit(EMB, GOAL, deadline_s=3.0)  # runs
    time.sleep(0.05)
    c.submit(EMB, GOAL, deadline_s=3.0)  # queues behind it ...
    time.sleep(0.05)
    newest = c.submit(EMB, GOAL, deadline_s=3.0)  # ... and is superseded by this one
    reply = wait_for(c.poll, timeout=5)
    assert reply is not None and reply.seq == newest
    assert c.stats.superseded == 2
    snap = server.snapshot()
    assert snap["rejects"]["cancelled"] == 1  # the queued one was never computed
    assert snap["models"]["cloud_head"]["rows"] == 2


def test_deadline_turns_into_a_counted_timeout(servers, clients):
    server = servers(slow_s=0.3, max_batch=1)
    c = clients(server.address)
    c.submit(EMB, GOAL, deadline_s=0.05)
    assert wait_for(lambda: c.stats.timeouts == 1)
    assert c.poll() is None
    assert c.stats.last_error.startswith("DEADLINE_EXCEEDED")
    assert c.infer(EMB, GOAL, timeout_s=0.05) is None
    assert wait_for(lambda: c.stats.timeouts == 2)


def test_bad_inputs_never_raise(servers, clients):
    server = servers()
    c = clients(server.address)
    for bad in (np.zeros(5), np.full((1, 24, 24), np.nan), np.full((1, 24, 24), 1e6), "x",
                np.zeros((2, 1, 24, 24))):
        assert isinstance(c.submit(bad, GOAL), int)
    assert isinstance(c.submit(EMB, [1.0, 2.0, 3.0]), int)
    assert c.stats.invalid == 6 and c.stats.sent == 0
    assert c.infer(np.zeros(3), GOAL) is None
    # a wrong-shaped embedding the client cannot know about is the server's to refuse
    c.submit(np.zeros((1, 20, 20), np.float32), GOAL, deadline_s=2)
    assert wait_for(lambda: c.stats.failed == 1)
    assert "INVALID_ARGUMENT" in c.stats.last_error


def test_max_in_flight_throttles_without_blocking(servers, clients):
    server = servers(slow_s=0.2, max_batch=1)
    c = clients(server.address, cancel_superseded=False, max_in_flight=2)
    for _ in range(3):
        c.submit(EMB, GOAL, deadline_s=3.0)
    assert c.stats.throttled == 1 and c.stats.sent == 2


def test_circuit_breaker_states():
    now = [0.0]
    b = CircuitBreaker(failures=3, open_s=1.0, max_open_s=3.0, clock=lambda: now[0])
    for _ in range(2):
        assert b.allow()
        b.failure()
    assert b.state == "closed"
    b.failure()
    assert b.state == "open" and not b.allow()
    now[0] = 1.01
    assert b.allow() and b.state == "half_open"
    assert not b.allow()  # one probe at a time
    b.failure()  # the probe failed: open again, twice as long
    assert b.state == "open" and b.open_s == 2.0
    now[0] = 2.5
    assert not b.allow()
    now[0] = 3.02
    assert b.allow()
    b.failure()
    assert b.open_s == 3.0  # capped
    now[0] = 6.1
    assert b.allow()
    b.success()
    assert b.state == "closed" and b.open_s == 1.0 and b.allow()


def test_breaker_stops_sending_to_a_dead_server_then_probes(clients):
    c = clients("127.0.0.1:1", breaker_failures=3, breaker_open_s=0.2)
    for _ in range(3):
        c.submit(EMB, GOAL, deadline_s=1.0)
        assert wait_for(lambda: c.in_flight == 0)
    assert c.stats.failed + c.stats.timeouts == 3 and c.breaker.state == "open"
    c.submit(EMB, GOAL)
    assert c.stats.short_circuited == 1 and c.stats.sent == 3
    time.sleep(0.25)
    c.submit(EMB, GOAL, deadline_s=1.0)  # the half-open probe
    assert c.stats.sent == 4
    assert wait_for(lambda: c.breaker.state == "open") and c.breaker.open_s == 0.4
    assert c.stats.breaker_opens == 2


def test_reconnects_after_a_server_restart(servers, clients, models):
    server = servers()
    port = server.port
    c = clients(server.address, breaker_failures=2, breaker_open_s=0.1, max_backoff_s=0.5)
    assert c.infer(EMB, GOAL, 2.0) is not None
    server.stop(grace=0)
    assert c.infer(EMB, GOAL, 0.5) is None
    servers(port=port)
    reply = wait_for(lambda: c.infer(EMB, GOAL, 0.5), timeout=10)
    assert reply is not None
    np.testing.assert_allclose(reply.action, expected(models), atol=1e-5)
    assert c.breaker.state == "closed" and c.stats.failed >= 1


def test_token_and_tls(servers, clients, tmp_path):
    cert, key = make_self_signed(tmp_path)
    (tmp_path / "token").write_text("# the car's token\ncar-7-token\n")
    assert read_tokens(tmp_path / "token") == ["car-7-token"]
    server = servers(tokens=("car-7-token",), tls_cert=cert, tls_key=key)
    address = f"localhost:{server.port}"
    good = clients(address, token_file=tmp_path / "token", tls_ca=cert)
    assert good.infer(EMB, GOAL, 5.0) is not None
    no_token = clients(address, tls_ca=cert)
    assert no_token.infer(EMB, GOAL, 5.0) is None
    assert no_token.stats.last_error.startswith("UNAUTHENTICATED")
    with pytest.raises(ValueError, match="token file"):
        CloudClient(address, token_file=tmp_path / "missing")


def test_wait_reply_sleeps_until_the_reply_and_no_longer(servers, clients):
    server = servers(slow_s=0.1, max_batch=1)
    c = clients(server.address)
    seq = c.submit(EMB, GOAL, deadline_s=2.0)
    t0 = time.monotonic()
    assert c.wait_reply(seq, 0.02) is None  # not there yet: waited the 20 ms asked, no more
    assert 0.018 <= time.monotonic() - t0 < 0.09
    got = c.wait_reply(seq, 2.0)
    waited = time.monotonic() - t0
    assert got is not None and got.seq == seq and 0.09 <= waited < 0.6  # woken by the reply


def test_the_client_is_the_agents_cloud_port(servers, clients, models):
    server = servers()
    c = clients(server.address, payload_bytes_hint=1160)
    assert c.payload == "embedding" and c.bytes_per_request == 1160
    seq = c.request(0.0, EMB, GOAL, 2.0)
    action = c.reply(seq, 0.0, 2.0)
    np.testing.assert_allclose(action, expected(models), atol=1e-5)
    assert 0 < c.latency(seq) < 2.0 and c.bytes_per_request == c.last_request_bytes
    assert c.latency(seq + 1) is None


def test_emulated_latency_holds_real_replies_back_on_the_wall_clock(servers, clients):
    server = servers()
    c = clients(server.address, emulate=NetworkEmulator("const:0.15", 0))
    seq = c.request(0.0, EMB, GOAL, 2.0)
    assert c.reply(seq, 0.0, 0.05) is None  # the real reply is in after ~2 ms, held back
    assert c.reply(seq, 0.0, 1.0) is not None
    assert 0.15 <= c.latency(seq) < 0.5
    lossy = clients(server.address, emulate=NetworkEmulator("const:0.0,loss=0.999", 0))
    assert lossy.infer(EMB, GOAL, 0.3) is None and lossy.stats.emulated_lost == 1


def test_a_token_is_never_sent_in_the_clear_to_another_host(tmp_path):
    (tmp_path / "token").write_text("secret\n")
    with pytest.raises(ValueError, match="in the clear"):
        CloudClient("10.1.2.3:8001", token_file=tmp_path / "token")
    CloudClient("127.0.0.1:8001", token_file=tmp_path / "token").close()  # loopback is fine
    CloudClient("10.1.2.3:8001", token_file=tmp_path / "token", tls=True).close()


def waiter(client, seq, timeout_s=600.0):
    """wait_reply on a thread: (done event, result list), so a wrong wait fails, not hangs."""
    done, got = threading.Event(), []

    def wait():
        got.append(client.wait_reply(seq, timeout_s))
        done.set()

    threading.Thread(target=wait, daemon=True).start()
    return done, got


def test_wait_reply_gives_up_at_once_when_no_reply_can_come(clients):
    with socket.socket() as s:  # a port nothing listens on: the RPC fails, and says so
        s.bind(("127.0.0.1", 0))
        dead = f"127.0.0.1:{s.getsockname()[1]}"
    c = clients(dead)
    done, got = waiter(c, c.submit(EMB, GOAL, deadline_s=600.0))
    assert done.wait(120) and got == [None]  # not the 600 s asked
    assert c.stats.failed + c.stats.timeouts >= 1
    throttled = clients(dead, max_in_flight=0)  # never sent at all
    done, got = waiter(throttled, throttled.submit(EMB, GOAL, deadline_s=600.0))
    assert done.wait(120) and got == [None] and throttled.stats.throttled == 1


def test_a_reply_the_emulation_loses_is_waited_for(servers, clients):
    server = servers()
    c = clients(server.address, emulate=NetworkEmulator("const:0.0,loss=0.999", 0))
    done, _ = waiter(c, c.submit(EMB, GOAL, deadline_s=60.0))
    assert wait_for(lambda: c.stats.emulated_lost == 1, 60.0)
    assert not done.wait(0.3)  # a car cannot know its packet is lost: it waits
    c.submit(EMB, GOAL, deadline_s=60.0)  # a newer request ends the wait
    assert done.wait(60)


class ScriptedClient:
    """A real client's side as LockstepCloud sees it: each request's real answer (or None),
    and the wall-clock waits it was asked for."""

    payload, bytes_per_request = "embedding", 1160

    def __init__(self, answers):
        self.answers, self.seq, self.waits, self.resets = list(answers), 0, [], 0

    def request(self, t, x, goal, deadline_s):
        self.seq += 1
        return self.seq

    def reply(self, seq, elapsed_s, wait_s):
        self.waits.append(wait_s)
        return self.answers[seq - 1]

    def reset(self, seed=None):
        self.resets += 1


@pytest.mark.parametrize("seed", range(12))
def test_lockstep_replies_follow_the_modelled_delay_whatever_the_wall_clock(seed):
    rng = np.random.default_rng(seed)
    n = 60
    answers = [None if rng.random() < 0.2 else rng.uniform(-1, 1, 2) for _ in range(n)]
    spec = "gaussian:0.04,0.0004,loss=0.1"
    link = LockstepCloud(ScriptedClient(answers), spec, seed=0, answer_timeout_s=7.0)
    link.reset(seed)
    model = NetworkEmulator(spec, seed)  # the same draws, one per request
    carried = 0
    for k in range(n):
        delay = model.delay(1160)
        carried += delay is not None
        seq = link.request(0.05 * k, EMB, GOAL, 0.05)
        elapsed, wait = rng.choice([0.0, 0.05, 0.1]), rng.uniform(0.0, 0.08)
        got = link.reply(seq, elapsed, wait)
        in_time = delay is not None and answers[k] is not None and delay <= elapsed + wait
        assert (got is not None) == in_time
        if in_time:
            np.testing.assert_array_equal(got, answers[k])
        assert link.latency(seq) == delay
        assert link.reply(seq, 10.0, 0.0) is (answers[k] if delay is not None else None)
    # each real answer the model does not lose is fetched once, on its own wall-clock bound
    assert link.client.waits == [7.0] * carried


def test_a_slow_real_server_changes_nothing_in_lockstep(servers, clients, models):
    server = servers(slow_s=0.3, max_batch=1)  # 6x the car's 50 ms period, every answer
    wall = clients(server.address)
    assert wall.reply(wall.request(0.0, EMB, GOAL, 0.05), 0.0, 0.05) is None  # late
    link = LockstepCloud(clients(server.address), "none", 0)
    for _ in range(3):
        seq = link.request(0.0, EMB, GOAL, 0.05)
        np.testing.assert_allclose(link.reply(seq, 0.0, 0.05), expected(models), atol=1e-5)
        assert link.latency(seq) == 0.0  # what the wait costs, in simulated time
    late = LockstepCloud(clients(server.address), "const:0.08", 0)
    assert late.reply(late.request(0.0, EMB, GOAL, 0.05), 0.0, 0.05) is None  # the model's


def test_closing_a_client_leaves_no_thread_raising(monkeypatch):
    """gRPC's connectivity poller, closed under, raised "Cannot monitor channel state: Channel
    closed!" in its own thread: a traceback on the car's console at shutdown. Clients to a port
    nothing listens on (the poller busiest: the state keeps changing), closed at once or after
    a wait_ready that timed out, leave no thread exception behind."""
    raised = []
    monkeypatch.setattr(threading, "excepthook", lambda args: raised.append(args.exc_value))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = f"127.0.0.1:{s.getsockname()[1]}"
    for i in range(24):
        c = CloudClient(dead)
        if i % 2:
            assert not c.wait_ready(timeout_s=0.05)
        else:
            time.sleep(0.05 * (i % 4))  # closed at different points of the poller's 0.2 s
        c.close()
    time.sleep(0.5)  # a poller left running would raise within its next 0.2 s watch
    assert raised == []
