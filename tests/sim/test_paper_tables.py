"""The issue's checks as paper-tables computes them from the rows (paired comparisons over the
same episodes), and what results.md lists."""

import pytest

from sim.paper_tables import checks, write_results

DIFFICULTY = (-6.0, -2.0, 0.0, 2.0, 6.0, 0.0)  # what each episode costs every method alike


def _row(method, ens, ns=50.0, cloud=0.2, sr=0.0, noise=None):
    """A row over six shared episodes: ENS = ens + the episode's difficulty (+ own noise)."""
    noise = noise or (0.0,) * len(DIFFICULTY)
    per = [{"route": f"r{i % 3}", "seed": i, "ENS": ens + d + e, "NS": ns + d, "SR": sr,
            "cloud_fraction": cloud} for i, (d, e) in enumerate(zip(DIFFICULTY, noise, strict=True))]
    return {"method": method, "ENS": ens, "NS": ns, "SR": sr, "RC": ns,
            "infractions_per_m": 0.0, "energy_J_per_m": 5.0, "fps": 100.0,
            "cloud_fraction": cloud, "episodes": len(per), "per_episode": per,
            "ci95": {k: 0.0 for k in ("ENS", "NS", "SR", "RC", "infractions_per_m",
                                      "energy_J_per_m", "fps", "cloud_fraction")}}


def _by(result):
    return {c["check"]: c for c in result}


ABOVE = "none/crowd: UniLCD + history ENS above every baseline"
EVERY_CI = "none/crowd: every paired ENS difference to a baseline has its 95 % interval above 0"
RATIO = ("none/crowd: ENS >= 1.2x the best baseline outside the hand rules, ratio interval's "
         "lower bound >= 1.1")
NS_RANDOM = "none/crowd: NS >= random's NS + 10 at its cloud fraction"
K4 = "none/crowd: k = 4 beats k = 0 (ENS, interval above 0)"


def test_the_learned_router_must_beat_the_best_baseline_and_1_2x_at_crowd():
    rows = [_row("local", 40.0), _row("periodic5", 45.0), _row("random", 30.0, ns=60.0),
            _row("unilcd", 50.0), _row("unilcd-history", 53.0, ns=71.0)]
    got = _by(checks({("none", "crowd"): rows}))
    assert got[ABOVE]["ok"] and got[EVERY_CI]["ok"]
    assert got[ABOVE]["detail"].startswith("closest periodic5: ENS 53.00 vs 45.00, difference "
                                           "+8.00 [+8.00, +8.00], ratio 1.178")
    assert got[ABOVE]["comparison"]["diff_ci95"] == [8.0, 8.0]
    assert not got[RATIO]["ok"]  # 53 / 45 = 1.18 < 1.2
    assert got[NS_RANDOM]["ok"]  # 71 - 60 = 11 >= 10
    assert got[K4]["ok"]
    assert not got["none/crowd: SR >= 30 %"]["ok"]
    rows[-1] = _row("unilcd-history", 54.5, ns=69.9, sr=50.0)
    got = _by(checks({("none", "crowd"): rows}))
    assert got[RATIO]["ok"] and got[RATIO]["comparison"]["ratio_ci95"][0] >= 1.1
    assert not got[NS_RANDOM]["ok"]
    assert got["none/crowd: SR >= 30 %"]["ok"]


def test_the_hand_rules_are_baselines_but_not_the_ratio_s_reference():
    rows = [_row("periodic5", 40.0), _row("patient-probe", 56.0), _row("stall-probe", 50.0),
            _row("oracle", 90.0), _row("unilcd-history", 55.0)]
    got = _by(checks({("none", "crowd"): rows}))
    assert not got[ABOVE]["ok"] and "not above: patient-probe" in got[ABOVE]["detail"]
    assert "oracle" not in got[ABOVE]["detail"]  # a ceiling, not a baseline
    assert got[RATIO]["ok"] and got[RATIO]["detail"].startswith("best periodic5")


def test_a_difference_within_the_noise_fails_the_interval_check():
    noise = (9.0, -9.0, 8.0, -8.0, 7.0, -7.0)  # the router's own scatter, not shared
    rows = [_row("periodic5", 45.0), _row("unilcd", 45.0),
            _row("unilcd-history", 46.0, noise=noise)]
    got = _by(checks({("none", "crowd"): rows}))
    assert got[ABOVE]["ok"]  # above on average
    c = got[EVERY_CI]["comparison"]
    assert not got[EVERY_CI]["ok"] and c["diff_ci95"][0] < 0 < c["diff_ci95"][1]
    assert not got[K4]["ok"]
    high = _by(checks({("none", "high"): rows}))
    assert high["none/high: k = 4 beats k = 0 (ENS)"]["ok"]  # at High: the mean decides


def test_rows_from_other_episodes_are_not_compared():
    other = _row("periodic5", 45.0)
    other["per_episode"] = [{**e, "seed": e["seed"] + 100} for e in other["per_episode"]]
    with pytest.raises(ValueError, match="different episodes"):
        checks({("none", "crowd"): [other, _row("unilcd-history", 50.0)]})
    old = _row("periodic5", 45.0)
    del old["per_episode"]
    with pytest.raises(ValueError, match="without its episodes"):
        checks({("none", "crowd"): [old, _row("unilcd-history", 50.0)]})


def test_checks_cover_only_none_and_wifi_and_need_the_learned_router():
    rows = [_row("local", 40.0), _row("unilcd-history", 30.0)]
    got = checks({("paper-sync", "high"): rows, ("wifi", "high"): rows,
                  ("none", "high"): rows[:1]})
    assert [c["check"] for c in got] == ["wifi/high: UniLCD + history ENS above every baseline"]
    assert not got[0]["ok"]


def test_results_md_lists_the_methods_left_out(tmp_path):
    rows = [_row("local", 40.0), _row("unilcd-history", 44.0)]
    cond = {"name": "none", "latency": None, "mode": "deadline", "deadline_ms": 50.0,
            "density": "high", "pedestrians": 30, "episodes": 2}
    out = tmp_path / "results.md"
    write_results(out, tmp_path / "plots", {("none", "high"): rows}, {("none", "high"): cond},
                  {"models": "models/default", "episodes": 2, "per_seed": 1, "seeds": [0, 1],
                   "workers": 2, "seconds": 60.0,
                   "not_run": {"unilcd": "the bundle has no routers/unilcd.onnx"}})
    text = out.read_text()
    assert "`unilcd`: the bundle has no routers/unilcd.onnx" in text
    assert "[PASS] none/high: UniLCD + history ENS above every baseline: closest local: ENS " \
           "44.00 vs 40.00, difference +4.00 [+4.00, +4.00], ratio 1.100" in text
    assert "| local | +4.00 [+4.00, +4.00] | 1.100 [" in text  # the table's paired rows
    assert "on the evaluation split" in text


def test_a_partial_run_says_which_tables_are_missing(tmp_path):
    rows = [_row("local", 40.0), _row("unilcd-history", 44.0)]
    cond = {"name": "none", "latency": None, "mode": "deadline", "deadline_ms": 50.0,
            "density": "high", "pedestrians": 30, "episodes": 2}
    out = tmp_path / "results.md"
    meta = {"models": "m", "episodes": 2, "per_seed": 1, "seeds": [0, 1], "workers": 2,
            "seconds": 60.0, "not_run": {}, "pending": ["wifi / high", "wifi / crowd"]}
    write_results(out, tmp_path / "plots", {("none", "high"): rows}, {("none", "high"): cond},
                  meta)
    assert "Partial: 1 of 3 tables; still to run (or interrupted): wifi / high, wifi / crowd" \
        in out.read_text()
    write_results(out, tmp_path / "plots", {("none", "high"): rows}, {("none", "high"): cond},
                  {**meta, "pending": []})
    assert "Partial" not in out.read_text()


def test_paper_tables_end_to_end_writes_tables_plots_and_rows(exported_bundle, tmp_path):
    import json
    import subprocess
    import sys

    out, plots = tmp_path / "results.md", tmp_path / "plots"
    r = subprocess.run([sys.executable, "-m", "sim", "paper-tables", "--models",
                        str(exported_bundle), "--out", str(out), "--plots", str(plots),
                        "--episodes", "1", "--seeds", "0", "--densities", "low", "--conditions",
                        "none", "--paper-conditions", "", "--methods", "local,periodic2",
                        "--workers", "1", "--no-progress"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    text = out.read_text()
    assert "## none, low" in text and "Partial" not in text and "1 episodes per" in text
    doc = json.loads((plots / "none-low.json").read_text())
    assert [x["method"] for x in doc["rows"]] == ["local", "periodic2"]
    assert doc["plan"] == {"episodes_per_seed": 1, "seeds": [0], "split": "evaluation",
                           "routes": "eval"}
    for x in doc["rows"]:
        assert x["split"] == "evaluation"
        assert [(e["route"], e["seed"]) for e in x["per_episode"]] == [("eval_straight_long", 0)]
    assert "none-low.json" in text
    assert (plots / "none-low.png").stat().st_size > 10_000
    assert doc["rows"][0]["run"]["inputs"]["local_head.onnx"] == sha256(exported_bundle)

    # --reuse keeps both rows (same files, condition and episodes) and runs only the new one
    r = subprocess.run([sys.executable, "-m", "sim", "paper-tables", "--models",
                        str(exported_bundle), "--out", str(out), "--plots", str(plots),
                        "--episodes", "1", "--seeds", "0", "--densities", "low", "--conditions",
                        "none", "--paper-conditions", "", "--methods", "local,periodic2,periodic5",
                        "--workers", "1", "--no-progress", "--reuse"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "1 methods x 1 episodes (2 rows kept: local, periodic2)" in r.stdout
    again = json.loads((plots / "none-low.json").read_text())
    assert again["rows"][:2] == doc["rows"] and again["rows"][2]["method"] == "periodic5"
    assert "All rows from the run of" in out.read_text()


def sha256(bundle) -> str:
    import hashlib

    return hashlib.sha256((bundle / "local_head.onnx").read_bytes()).hexdigest()


def test_reuse_keeps_a_row_only_when_its_inputs_condition_and_plan_match(exported_bundle,
                                                                         tmp_path):
    import json

    from onboard.bundle import load_bundle
    from sim.paper_tables import kept_rows, machine_kind, method_inputs, provenance

    bundle = load_bundle(exported_bundle)
    cond, plan = {"name": "none", "density": "high"}, {"episodes_per_seed": 2, "seeds": [0]}
    row = {"method": "local", "run": {"date": "d1", "commit": "c1", "machine": machine_kind(),
                                      "inputs": method_inputs("local", bundle)}}
    path = tmp_path / "t.json"

    def kept(rows, c=cond, p=plan, methods=("local", "cloud")):
        path.write_text(json.dumps({"condition": c, "plan": p, "rows": rows}))
        return kept_rows(path, cond, plan, {m: method_inputs(m, bundle) for m in methods},
                         machine_kind())

    assert list(kept([row])) == ["local"]
    assert kept([row], c={**cond, "density": "crowd"}) == {}
    assert kept([row], p={**plan, "seeds": [0, 1]}) == {}
    assert kept([row], methods=("cloud",)) == {}
    stale = {**row, "run": {**row["run"], "inputs": {**row["run"]["inputs"],
                                                     "cloud_head.onnx": "0" * 64}}}
    assert kept([stale]) == {}  # another cloud head made it
    assert kept([{"method": "local"}]) == {}  # no provenance: never kept
    elsewhere = {**row, "run": {**row["run"], "machine": "another CPU"}}
    assert kept([elsewhere]) == {}  # other floating-point results: not the same episodes
    assert method_inputs("random", bundle)["random_p_from"] == "unilcd-history"
    assert "router.onnx" in method_inputs("unilcd-history", bundle)
    assert method_inputs("lidar-tuned", bundle)["lidar_caster"] == "analytic"
    assert "lidar_caster" not in method_inputs("stall-probe", bundle)  # it never reads a range
    fresh = {"method": "cloud", "run": {"date": "d2", "commit": "c2"}}
    assert provenance([row, fresh]) == (f"Rows from the run of d1 at commit c1 on {machine_kind()}: "
                                        "local; of d2 at commit c2: cloud (kept rows read the same "
                                        "bundle files: sha256 in the JSON).")


def test_a_trace_of_this_checkout_is_shown_by_its_repo_path():
    from pathlib import Path

    import sim
    from sim.paper_tables import shown_latency

    root = Path(sim.__file__).resolve().parent.parent
    assert shown_latency(f"trace:{root}/sim/data/wifi.csv") == "trace:sim/data/wifi.csv"
    assert shown_latency("gaussian:0.5,0.1") == "gaussian:0.5,0.1"
