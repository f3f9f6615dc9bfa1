"""The analyser's command line: summary, report, chunking, resume, shards, the integration check.
Bad input: test_cli_input.py; interrupts: test_interrupts.py; the studies' parts: test_study_parts.py."""
import html.parser
import json
import pathlib

import jax
import numpy as np
import pytest

from studies import report, worst_case
from studies._cli import run_cli
from studies._store import load_samples

from conftest import LITERAL, run_worst_case as run

KEYS = {"samples", "seed", "controller", "tracking_error_deg", "tracking_bound_deg", "digging_error", "cost",
        "containment", "eta_bound", "failed_samples", "scenario", "timing"}


@pytest.fixture(scope="module")
def four(tmp_path_factory):
    """The literal configuration, 4 samples (it fails: the NOT-held paths), run without
    --out from a fresh folder (test_default_out_is_a_new_folder_each_run runs a second one there)."""
    import os

    home = tmp_path_factory.mktemp("wc4")
    cwd = os.getcwd()
    os.chdir(home)
    try:
        assert run(["--samples", 4, "--chunk", 4, "--seed", 3, "--config", LITERAL, "--integration-check", 1]) == 0
    finally:
        os.chdir(cwd)
    return (home / "reports" / "worst_case" / "latest").resolve()


def test_summary_keys_and_values(four):
    s = json.loads((four / "summary.json").read_text())
    assert KEYS <= set(s)
    assert s["samples"] == 4 and s["controller"] == "paper"
    for j in ("boom", "stick", "bucket"):
        assert set(s["tracking_error_deg"][j]) == {"max", "p99", "mean"}
    assert s["containment"]["checks"] == 4 * 100 * 3
    # the set arithmetic itself: no violation while every earlier disturbance was in bound
    assert s["containment"]["violations_while_assumptions_held"] == 0
    assert s["cost"]["violations_while_assumptions_held"] == 0
    assert 0 < s["scenario"]["epsilon"] < 1
    assert {"compile_s", "run_s", "samples_per_s", "device"} <= set(s["timing"])
    a = load_samples(four)
    assert a["max_e"].shape == (4, 3) and a["kc_mean"].shape == (4,)
    # failed samples are counted, not dropped
    assert s["failed_samples"] == int((~a["finite"].astype(bool)).sum())
    # the literal configuration is reported as not holding when anything was violated
    if s["containment"]["violations"] or s["eta_bound"]["violations"] or s["failed_samples"]:
        assert not s["guarantee_held"] and "NOT" in s["verdict"]


def test_report_self_contained_html(four):
    text = (four / "report.html").read_text()
    assert text.startswith("<!DOCTYPE html>")
    html.parser.HTMLParser().feed(text)
    assert "http://" not in text and "https://" not in text
    assert text.count("data:image/png;base64,") >= 4
    assert run_cli(report.main, [str(four)]) == 0


@pytest.mark.slow
@pytest.mark.manual
def test_chunking_gives_the_same_samples_and_summary(tmp_path):
    # The two-rate loop tracks; the literal 10 Hz loop diverges, and a diverging run
    # amplifies the round-off differences between batch shapes.
    cfg = pathlib.Path(__file__).parents[1] / "configs" / "two_rate.toml"
    for chunk in (4, 2):
        assert run(["--samples", 4, "--chunk", chunk, "--out", tmp_path / str(chunk), "--config", cfg,
                    "--integration-check", 0]) == 0
    a, b = load_samples(tmp_path / "4"), load_samples(tmp_path / "2")
    np.testing.assert_array_equal(a["kc_mean"], b["kc_mean"])  # same samples, by seed and index
    for k in ("max_e", "max_tip_err", "max_cost_ratio"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-6)
    for k in ("containment_violations", "cost_violations", "eta_violations", "finite"):
        np.testing.assert_array_equal(a[k], b[k])


def test_resume_recomputes_only_missing_chunks(tmp_path):
    assert run(["--samples", 4, "--chunk", 2, "--out", tmp_path, "--seed", 3, "--config", LITERAL,
                "--integration-check", 0]) == 0
    first = json.loads((tmp_path / "summary.json").read_text())
    # an interrupted run: one chunk gone; --resume recomputes only that one
    chunks = sorted((tmp_path / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 2
    chunks[1].unlink()
    assert run(["--samples", 4, "--chunk", 2, "--out", tmp_path, "--seed", 3, "--resume", "--config", LITERAL,
                "--integration-check", 0]) == 0
    again = json.loads((tmp_path / "summary.json").read_text())
    assert again["tracking_error_deg"] == first["tracking_error_deg"]
    # the timing is the last segment's, and says so
    assert (again["timing"]["samples_run"], again["timing"]["samples_kept"]) == (2, 2)
    assert first["timing"]["samples_kept"] == 0
    assert "Resumed: 2 of the 4 samples were kept" in (tmp_path / "report.html").read_text()
    # resume refuses another configuration
    assert run(["--samples", 4, "--chunk", 2, "--out", tmp_path, "--seed", 4, "--resume", "--config", LITERAL,
                "--integration-check", 0]) == 2


@pytest.mark.slow
@pytest.mark.manual
def test_falsify_and_adversarial_command_lines(four, tmp_path):
    """worst_case --adversarial: its summary, the saved realisations, the ranges kept; and
    studies.falsify refuses a baseline of another configuration. (The falsify command line
    against a baseline of its own configuration: test_falsify_runs_split_over_two_processes.)"""
    from studies import falsify

    # a baseline of another configuration is refused before any compute
    cfg = pathlib.Path(__file__).parents[1] / "configs" / "two_rate.toml"
    assert run_cli(falsify.main, ["--config", str(cfg), "--baseline", str(four), "--out", str(tmp_path / "x")]) == 2
    adv = tmp_path / "adv"
    assert run(["--samples", 4, "--chunk", 4, "--seed", 3, "--out", adv, "--config", LITERAL, "--adversarial", 2,
                "--adversarial-budget", 300, "--integration-check", 0,
                "--adversarial-rounds", 2]) == 0  # bucket, 2 starts
    sa = json.loads((adv / "summary.json").read_text())
    assert sa["adversarial"]["k"] == 4 and "random samples only" in sa["adversarial"]["note"]
    assert sa["adversarial"]["objectives"] == ["bucket"] and sa["adversarial"]["rounds"] == 2
    assert sa["adversarial"]["steps"] >= 1 and "warning" not in sa["adversarial"]  # really searched
    assert np.load(adv / "adversarial.npz")["peak_e_sub"].shape == (4, 3)
    # the second round starts from the 2 worst of the random samples and the first round's realisations
    # (-1 - row): the first round's worst is one of its starts (the literal loop, which loses the arm,
    # amplifies the round-off of the unit coordinates and of the gradient program, so its values are
    # not compared)
    per = sa["adversarial"]["per_objective"]
    assert set(per) == {"bucket", "bucket (round 2)"}
    first = np.load(adv / "adversarial.npz")["peak_e_sub"][:2, 2]
    assert -1 - int(np.argmax(first)) in per["bucket (round 2)"]["start_indices"]
    # the search keeps each start's best iterate: the worst found is at least the random worst (to the
    # round-off the literal loop amplifies between a batch of 2 and one of 4)
    assert sa["adversarial"]["worst"]["bucket"] >= sa["objectives_random"]["bucket"] * (1 - 1e-6)
    assert "adversarial" in (adv / "report.html").read_text()


def test_report_in_a_real_browser(four):
    """The page as a reader meets it in headless Chromium: every image decodes, the console
    shows no error, and the verdict box is on the first screen (1280 x 900)."""
    from studies import _browser

    try:
        with _browser.browser(1280, 900) as drv:
            f = _browser.inspect(drv, four / "report.html")
    except _browser.BrowserUnavailable as e:
        pytest.skip(f"no headless Chromium here: {e}")
    assert len(f["images"]) >= 4
    assert all(i["complete"] and i["width"] > 0 for i in f["images"]), f["images"]
    assert f["console_errors"] == []
    assert f["verdict_visible"] and 0 <= f["verdict_top"] < f["viewport_height"]
    assert _browser.problems(f) == []  # the screenshot study's check agrees
    s = json.loads((four / "summary.json").read_text())
    assert f["verdict_headline"].startswith("Guarantee held" if s["guarantee_held"] else "Guarantee NOT held")


def test_report_frame_provenance_and_configuration(four):
    """Verdict first, a bound shown only where it held, provenance and the configuration
    table with units."""
    s = json.loads((four / "summary.json").read_text())
    p = s["provenance"]
    assert p["command"].startswith("python -m studies.worst_case") and p["seed"] == 3
    assert {"date", "exjax_version", "git_commit", "jax_version", "devices"} <= set(p)
    text = (four / "report.html").read_text()
    assert text.index('id="verdict"') < text.index("<h2>")  # the verdict before any section
    assert 'id="provenance"' in text and 'id="configuration"' in text
    assert "<td><code>kc_range</code></td><td>117600, 245000</td><td>N/m^2</td>" in text
    if s["containment"]["violations"]:  # the set bound is named violated, not shown as a bound
        assert "VIOLATED (" in text


def test_non_empty_out_needs_force(four, capsys):
    """An existing non-empty --out is refused before any compute; nothing in it changes."""
    before = {f.name: f.stat().st_mtime_ns for f in four.iterdir()}
    assert run(["--samples", 4, "--out", four]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --out") and "--force" in err and "\n" not in err
    assert {f.name: f.stat().st_mtime_ns for f in four.iterdir()} == before


def test_default_out_is_a_new_folder_each_run(four, monkeypatch):
    """Without --out, two runs write two folders under reports/worst_case and latest points
    to the second: nothing is overwritten."""
    root = four.parent
    monkeypatch.chdir(root.parents[1])
    first = (four / "summary.json").read_text()
    assert run(["--samples", 4, "--chunk", 4, "--seed", 3, "--config", LITERAL, "--integration-check", 0]) == 0
    assert (four / "summary.json").read_text() == first
    runs = sorted(p for p in root.iterdir() if p.name != "latest")
    assert len(runs) == 2 and all((r / "report.html").exists() for r in runs)
    assert all(r.name.endswith("literal-paper-n4-s3") or "literal-paper-n4-s3-" in r.name for r in runs)
    assert (root / "latest").resolve() == runs[-1].resolve()  # names sort by start time, then -2


def run_distributed(study, args, tmp_path, timeout=300):
    """``python -m studies.STUDY args`` as 2 processes on a localhost coordinator; their logs.
    Each process has the host devices of this one (the XLA_FLAGS the studies set on import),
    so it runs the programs an in-process run compiles, to the bit, and finds them in the
    persistent compilation cache that run filled."""
    import os
    import socket
    import subprocess
    import sys

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={len(jax.local_devices())}")
    cmd = [sys.executable, "-m", f"studies.{study}", *map(str, args), "--coordinator", f"127.0.0.1:{port}",
           "--num-processes", "2"]
    outs = [open(tmp_path / f"{study}_p{i}.log", "w") for i in range(2)]  # files, not pipes: none blocks
    procs = [subprocess.Popen(cmd + ["--process-id", str(i)], env=env, stdout=outs[i], stderr=subprocess.STDOUT,
                              cwd=pathlib.Path(__file__).parents[1]) for i in range(2)]
    try:
        for p in procs:
            p.wait(timeout=timeout)
    finally:  # a hung or failed run leaves no process behind
        for p, f in zip(procs, outs):
            if p.poll() is None:
                p.kill()
            f.close()
    logs = [(tmp_path / f"{study}_p{i}.log").read_text() for i in range(2)]
    assert [p.returncode for p in procs] == [0, 0], logs
    return logs


def test_shards_merge_to_the_single_run_summary(tmp_path, capsys):
    """Two shards run apart (--shard 0/2, 1/2) and merged (studies.merge) give the summary
    and per-sample arrays of one run on the same seed and N; a shard missing is refused.
    Two processes on JAX's distributed runtime (a coordinator on localhost, one CPU device
    each) give those of one process on one device."""
    from studies import merge

    base = ["--samples", 4, "--chunk", 2, "--seed", 3, "--config", LITERAL, "--integration-check", 0]
    assert run(base + ["--out", tmp_path / "single"]) == 0
    for i in (0, 1):
        assert run(base + ["--shard", f"{i}/2", "--out", tmp_path / f"s{i}"]) == 0
        assert not (tmp_path / f"s{i}" / "summary.json").exists()
    assert run_cli(merge.main, [str(tmp_path / "s0"), "--out", str(tmp_path / "m")]) == 2  # shard 1 missing
    (tmp_path / "a_file").write_text("x")  # a file for a shard's folder (it was NotADirectoryError's traceback)
    assert run_cli(merge.main, [str(tmp_path / "a_file"), "--out", str(tmp_path / "m")]) == 2
    assert "exactly once" in capsys.readouterr().err
    assert run_cli(merge.main, [str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "m")]) == 0
    one, merged = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("single", "m"))
    for key in ("timing", "provenance"):
        one.pop(key), merged.pop(key)
    assert merged == one
    a, b = load_samples(tmp_path / "single"), load_samples(tmp_path / "m")
    assert set(a) == set(b) and not (tmp_path / "m" / "samples.partial").exists()
    assert all(isinstance(v, np.memmap) for v in a.values())  # mapped, not read
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    # the same run as 2 processes on JAX's distributed runtime, each with this process's
    # devices: the per-device batch, and so the compiled program, is the single run's
    logs = run_distributed("worst_case", base + ["--out", tmp_path / "d"], tmp_path)
    assert "process 0 writes the summary" in logs[1]
    dist = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert dist["timing"]["processes"] == 2 and dist["provenance"]["processes"] == 2
    for key in ("timing", "provenance"):
        dist.pop(key)
    assert dist == one
    c = load_samples(tmp_path / "d")
    for k in a:
        np.testing.assert_array_equal(a[k], c[k])


@pytest.mark.slow
@pytest.mark.manual
def test_falsify_runs_split_over_two_processes(four, tmp_path):
    """studies.falsify on 2 processes against a worst_case baseline of the same configuration:
    process 0 takes the first run (gradient, its budget counted in its measured gradient cost,
    which every process receives), process 1 the second (random), and process 0 summarises
    both; the random run is the one this process finds alone, bit for bit; the summary's
    fields, the saved realisations that re-run, the ranges kept. (Process 0 runs the gradient:
    its devices are this process's, so it finds the gradient program in the compilation cache;
    process 1's are others.)"""
    from studies import falsify

    # the budget leaves room for one gradient step of 2 starts after the pool (10) for a measured
    # cost of a gradient up to 45 simulations (it is timed: 17-30 here; at 60 a cost of 28 left none)
    base = ["--objective", "bucket", "--budget", 100, "--runs", 1, "--starts", 2, "--seed", 3, "--config", LITERAL,
            "--baseline", four]
    assert run_cli(falsify.main, [*map(str, base), "--method", "random", "--out", str(tmp_path / "one")]) == 0
    logs = run_distributed("falsify", base + ["--method", "gradient", "random", "--out", tmp_path / "d"], tmp_path)
    assert "process 0 writes the summary" in logs[1] and "waiting for process 0's measurement" in logs[1]
    d, one = (json.loads((tmp_path / k / "summary.json").read_text()) for k in ("d", "one"))
    assert d["processes"] == 2 and [e["method"] for e in d["results"]] == ["gradient", "random"]
    g, rd, r1 = d["results"][0], d["results"][1], one["results"][0]
    for k in ("best", "best_per_run", "history", "sims_used_per_run", "best_all_objectives"):
        assert rd[k] == r1[k], k
    assert g["timing"]["grad_cost_sims"] > 1 and max(g["sims_used_per_run"]) <= 100 and g["npz_rerun_bitwise"]
    assert len(g["history"][0]) >= 2  # the pool and a gradient step
    assert sorted(f.name for f in (tmp_path / "d" / "runs").iterdir()) == ["bucket_gradient_000.npz",
                                                                           "bucket_random_000.npz"]
    base_s = json.loads((four / "summary.json").read_text())
    for e in d["results"]:
        assert {"objective", "method", "runs", "budget", "best", "best_per_run", "falsified_runs",
                "median_sims_to_falsify", "random_best_10000", "timing"} <= set(e)
        # the literal loop diverges: the batched search and a single forward run may differ by
        # amplified round-off (recorded), but the saved file re-runs bit for bit
        assert e["npz_rerun_bitwise"] and e["inside_ranges"] and isinstance(e["reproduced"], bool)
        assert e["search_rel_diff"] >= 0 and (tmp_path / "d" / e["npz"]).exists()
        assert e["random_best_10000"] == pytest.approx(base_s["objectives_random"]["bucket"], rel=1e-12)
    assert (tmp_path / "d" / "report.html").read_text().startswith("<!DOCTYPE html>")


def test_batch_runner_reuses_a_program_for_other_values_never_for_other_inputs(four):
    """BatchRunner(reuse=True), as worst_case runs it, takes the program this process compiled
    for a model of the same signature (``four``'s: the model is an argument, not a constant);
    another model's values give what a fresh compile gives; another seed is another program."""
    import dataclasses

    from exjax import montecarlo as mc
    from exjax import simulate as sim
    from studies._cli import load_config

    cfg = load_config(LITERAL)
    model, spec, key = sim.build_model(cfg), sim.spec_of(cfg), jax.random.key(3)
    first = mc.BatchRunner(model, cfg, spec, key, 4, reuse=True)
    other = sim.with_gains(model, cfg, dataclasses.replace(model.ctrl.gains, kp=model.ctrl.gains.kp * 2.0))
    reused = mc.BatchRunner(other, cfg, spec, key, 4, reuse=True)
    fresh = mc.BatchRunner(other, cfg, spec, key, 4)
    assert reused.compiled is first.compiled and fresh.compiled is not first.compiled
    a, b, c = first(0, 4), reused(0, 4), fresh(0, 4)
    for k in b:
        np.testing.assert_array_equal(b[k], c[k], err_msg=k)
    assert not np.array_equal(a["max_e"], b["max_e"])  # the gains reached the reused program
    assert mc.BatchRunner(model, cfg, spec, jax.random.key(4), 4, compile_now=False, reuse=True).compiled is None


def test_integration_check_agrees_or_says_not(four):
    """The integration check re-runs the run's worst samples by its fine-step program: a
    fine step that changes nothing agrees; one that moves a maximum past the tolerance is a
    failed check with the figure named. (``four`` ran it for real on the literal loop.)"""
    import types

    s = json.loads((four / "summary.json").read_text())
    ic = s["integration_check"]
    assert ic["reference"] == "RK4 at 1 ms" and set(ic["figures"]) == {"boom", "stick", "bucket", "digging_cm"}
    assert ic["converged"] == all(f["agree"] for f in ic["figures"].values())
    a = load_samples(four)
    spec = types.SimpleNamespace(ts=0.1, n_sub=100, plant_steps=1, integrator=types.SimpleNamespace(value="rk4"))
    same = lambda idx: {"peak_e_sub": a["peak_e_sub"][idx], "peak_tip_sub": a["peak_tip_sub"][idx]}  # noqa: E731
    assert worst_case.integration_check(a, same, 2, spec)["converged"]
    moved = lambda idx: {"peak_e_sub": a["peak_e_sub"][idx] * [1.0, 1.0, 1.05],  # noqa: E731
                         "peak_tip_sub": a["peak_tip_sub"][idx]}
    bad = worst_case.integration_check(a, moved, 2, spec)
    assert not bad["converged"] and "bucket" in bad["remark"] and bad["figures"]["bucket"]["agree"] is False
    assert bad["figures"]["stick"]["agree"]


def test_premise_floor_reads_the_worst_premises_and_refuses_other_runs(four, tmp_path, capsys):
    """The floor's premises are the largest realised values over random and searched
    realisations, failed samples left out; a run of another method, or no run, is a one-line
    error before any model is built."""
    from studies import premise_floor

    deg = np.pi / 180
    a = dict(finite=np.array([1, 1, 0]), max_observer_err=np.array([[[1, 2, 3], [10, 20, 30]],
                                                                     [[2, 1, 1], [5, 40, 10]],
                                                                     [[9, 9, 9], [99, 99, 99]]]) * deg,
             peak_accel=np.array([[1.0, 5, 3], [2, 1, 1], [50, 50, 50]]), max_payload_err=np.array([10.0, 30, 900]))
    b = dict(finite=np.array([1]), max_observer_err=np.array([[[0.5, 0.5, 4], [1, 1, 1]]]) * deg,
             peak_accel=np.array([[0.0, 0, 7]]), max_payload_err=np.array([40.0]))
    w = premise_floor.realised_premises([a, b])
    assert w["observer_angle_bound_deg"] == pytest.approx((2, 2, 4))
    assert w["observer_rate_bound_deg"] == pytest.approx((10, 40, 30))
    assert w["accel_bound"] == pytest.approx((2, 5, 7)) and w["payload_error"] == pytest.approx(40)
    # a per-period payload premise (A54) is scaled, all its terms, by the worst realised ratio
    # to it: the stated 1200 kg (A56), the bucket's capacity (1900 kg, A55) and the swept term
    from exjax.config import two_rate_config

    a["max_payload_err_ratio"], b["max_payload_err_ratio"] = np.array([0.2, 0.5, 9.0]), np.array([0.4])
    w = premise_floor.realised_premises([a, b], two_rate_config())
    assert w["payload_error"] == pytest.approx(0.5 * 1200) and w["payload_speed_bound"] == pytest.approx(0.5)
    w = premise_floor.realised_premises([a, b], two_rate_config(payload_error=5000.0))  # the capacity binds
    assert w["payload_error"] == pytest.approx(0.5 * 1900, rel=1e-6)
    assert run_cli(premise_floor.main, [str(four)]) == 2  # the literal run: no structured Omega_eta
    assert run_cli(premise_floor.main, [str(tmp_path)]) == 2  # no summary.json
    (tmp_path / "summary.json").write_text("{not json")
    assert run_cli(premise_floor.main, [str(tmp_path)]) == 2  # a malformed one
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("error: ") for e in err)


