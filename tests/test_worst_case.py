"""The analyser's command line: summary, report, chunking, resume, bad input."""
import html.parser
import json
import pathlib

import jax
import numpy as np
import pytest

from studies import report, worst_case
from studies._cli import run_cli
from studies._store import load_samples

KEYS = {"samples", "seed", "controller", "tracking_error_deg", "tracking_bound_deg", "digging_error", "cost",
        "containment", "eta_bound", "failed_samples", "scenario", "timing"}


LITERAL = pathlib.Path(__file__).parents[1] / "configs" / "literal.toml"
ELASTIC = "structure = 'two_rate'\nn_sub = 100\nsoil_contact = 'elastic'"  # a valid elastic-contact base
STRUCTURED = "structure = 'two_rate'\neta_method = 'structured'"  # valid alone


def run(args):
    """worst_case.main on args; without the integration check (a compile of its own) unless
    args ask for it (the ``four`` fixture does)."""
    args = [str(a) for a in args]
    return run_cli(worst_case.main, args if "--integration-check" in args else args + ["--integration-check", "0"])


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


@pytest.mark.parametrize("args", [
    ["--samples", "0"], ["--samples", "-5"], ["--samples", "abc"], ["--controller", "lqr"],
    ["--config", "/nonexistent.toml"], ["--dtype", "float16"], ["--chunk", "0"],
    ["--coordinator", "127.0.0.1:1"], ["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"],
    ["--distributed", "--shard", "0/2"], ["--num-processes", "0"],
    ["--config", "configs/literal.toml", "--adversarial", "1", "--adversarial-objective", "worst_noise"],
    ["--adversarial-rounds", "2"], ["--adversarial", "1", "--adversarial-rounds", "0"],
])
def test_bad_input_one_line_exit_2(args, capsys, tmp_path):
    assert run(args + ["--out", tmp_path]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err


@pytest.mark.parametrize("where", ["file", "/proc/exjax_cannot_write"])
def test_bad_output_path_one_line_exit_2(where, capsys, tmp_path):
    """An --out that names a file or a place that cannot be written is refused before any
    compute, like every other bad input."""
    out = tmp_path / "a_file" if where == "file" else pathlib.Path(where)
    if where == "file":
        out.write_text("keep me")
    assert run(["--samples", 2, "--out", out]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --out") and "\n" not in err
    if where == "file":
        assert out.read_text() == "keep me"


@pytest.mark.parametrize("body", ["kc_range = [245000.0, 117600.0]", "rho_range = [1800.0]", "this is not toml = =",
                                  "controller = 'nope'", "unknown_key = 1", "ts = nan", "kp = [1.0, -1.0, 1.0]",
                                  "eta_method = 'guess'", "eta_method = 'derived'",  # derived needs two-rate
                                  "structure = 'two_rate'\npayload_estimate = 'weighed'",
                                  "structure = 'two_rate'\nobserver_beta = 5.0",
                                  "structure = 'two_rate'\neta_method = 'derived'\npayload_error = 100.0",
                                  "integrator = 'rk5'", "plant_steps = 0", "plant_steps = 1.5",
                                  "soil_contact = 'sticky'", "soil_contact = 'elastic'",  # at 10 ms: too coarse (A58)
                                  "soil_contact = 'elastic'\ncontact_length = -0.01", "contact_length = 0.001",
                                  "contact_length_spread = 2.0",  # the fade has no contact length (A59)
                                  f"{ELASTIC}\ncontact_length_spread = 0.5", f"{ELASTIC}\ncontact_length_spread = nan",
                                  f"{ELASTIC}\ncontact_length = 0.008\ncontact_length_spread = 2.0",
                                  "payload_error_affine = [0.5, 100.0]",  # A68 is the derived/structured methods' premise
                                  *(f"{STRUCTURED}\npayload_error_affine = {v}" for v in ("[0.5]", "[0.5, 0.0]", "[nan, 100.0]",
                                                                                      "[-0.1, 100.0]", "['a', 1.0]"))])
def test_bad_config_one_line_exit_2(body, capsys, tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(body)
    assert run(["--config", f, "--out", tmp_path / "o"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    if "_range = " in body:  # a range's message names it (a one-element range said "not enough values to unpack")
        assert body.split(" = ")[0] in err, err


def test_broken_assumptions_are_counted_per_sample():
    """Soil outside the controller's ranges, arm mismatch and the derived method's stated
    ingredients each count the samples that broke them; a clean sample counts nowhere."""
    import dataclasses

    from exjax.config import two_rate_config
    from studies.summary import broken_assumptions

    cfg = two_rate_config()
    n = 5
    a = dict(finite=np.ones(n, bool), kc_min=np.full(n, 150e3), kc_max=np.full(n, 200e3),
             rho_min=np.full(n, 1700.0), rho_max=np.full(n, 1800.0), mass_scale=np.ones((n, 3)),
             max_payload_err=np.zeros(n), peak_accel=np.zeros((n, 3)), mismatch_violations=np.zeros(n, int),
             noise_violations=np.zeros(n, int), depth_violations=np.zeros(n, int),
             payload_cap_violations=np.zeros(n, int), payload_error_violations=np.zeros(n, int), max_observer_err=np.zeros((n, 2, 3)),
             da_violations=np.zeros(n, int), max_tube_ratio=np.zeros((n, 2, 3)), contact_violations=np.zeros(n, int))
    a["noise_violations"][4] = 2  # noise beyond its bound in two periods
    a["kc_max"][1] = 300e3  # soil above the assumed k_c range
    a["mass_scale"][2, 0] = 1.1  # heavier boom than the controller's model
    a["payload_error_violations"][3] = 1  # one period past its payload-error premise
    a["peak_accel"][3, 2] = cfg.accel_bound[2] + 1  # the same sample breaks two
    x = broken_assumptions(a, cfg)
    assert (x["samples_outside_soil_ranges"], x["samples_with_arm_mismatch"]) == (1, 1)
    assert (x["samples_payload_error_above_stated"], x["samples_accel_above_stated"]) == (1, 1)
    assert x["samples_noise_above_bound"] == 1
    assert x["samples_mismatch_premise_failed"] == 0 and x["samples_any_broken"] == 4
    # the premises checked since session 6: the envelope's depth, the payload cap, the
    # inner observer's error, delta_a's bound (the tube's)
    a["depth_violations"][0] = 1
    a["max_observer_err"][0, 1, 1] = np.deg2rad(cfg.observer_rate_bound_deg[1]) * 1.01
    a["da_violations"][1] = 3
    a["payload_cap_violations"][3] = 1
    x = broken_assumptions(a, cfg)
    assert (x["samples_deeper_than_envelope"], x["samples_observer_error_above_stated"]) == (1, 1)
    assert (x["samples_delta_a_above_bound"], x["samples_payload_above_cap"]) == (1, 1)
    assert x["samples_any_broken"] == 5
    # the elastic contact's force above k_c b h (A58): counted with the elastic contact only
    a["contact_violations"][4] = 1
    assert broken_assumptions(a, cfg)["samples_contact_above_failure"] == 1
    fade = broken_assumptions(a, dataclasses.replace(cfg, soil_contact="fade"))
    assert fade["samples_contact_above_failure"] == 0


def test_default_is_two_rate_and_literal_toml_is_the_paper_read_literally():
    from exjax.config import Config, two_rate_config

    assert worst_case.resolve_config(worst_case.parse([])) == two_rate_config()
    assert worst_case.resolve_config(worst_case.parse(["--config", str(LITERAL)])) == Config()


def test_shipped_two_rate_config_is_the_documented_default():
    """configs/two_rate.toml repeats exjax.config.TWO_RATE (a TOML file cannot import it):
    they must not drift apart."""
    from exjax.config import two_rate_config

    cfg = worst_case.load_config(pathlib.Path(__file__).parents[1] / "configs" / "two_rate.toml")
    assert cfg == two_rate_config()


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
                "--adversarial-budget", 300, "--integration-check", 0, "--adversarial-rounds", 2]) == 0  # bucket, 2 starts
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


def test_every_config_field_has_a_topic_and_unit():
    import dataclasses

    from exjax.config import Config
    from exjax.config_fields import FIELD_INFO

    assert set(FIELD_INFO) == {f.name for f in dataclasses.fields(Config)}
    assert all(len(v) == 3 and v[0] and v[2] for v in FIELD_INFO.values())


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


def test_progress_is_plain_lines_off_a_terminal(capsys, monkeypatch):
    from studies._cli import Progress

    p = Progress(3, "demo", every=0.0)
    for _ in range(3):
        p.update(1, "note")
    p.close()
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[-1].startswith("[demo] 3/3 samples") and "\r" not in "".join(lines) and len(lines) == 3
    import studies._cli as cli

    clock = iter([0.0, 1.0, 2.0])  # start, then the two updates: 1 sample run in 2 s
    monkeypatch.setattr(cli.time, "perf_counter", lambda: next(clock))
    q = Progress(10, "demo", every=0.0)  # a resumed run: what was kept does not count as speed
    q.update(9, "kept", kept=True)
    assert "nothing run yet" in capsys.readouterr().err
    q.update(1)
    assert "2 s per sample" in capsys.readouterr().err  # not (9 + 1) / 2 = 5 samples/s


def test_config_hash_keeps_older_runs_resumable():
    """A key added later, at the value older runs had, leaves the run hash as it was (a run
    saved before it can still be resumed, merged, used as a baseline); another value does not."""
    import dataclasses
    import types

    from exjax.config import LATER_KEYS, comparable, two_rate_config

    args = types.SimpleNamespace(seed=0, dtype="float64", chunk=250)
    # the default before A54, A55, A58, A59, A61 and A68
    cfg = dataclasses.replace(two_rate_config(), payload_speed_bound=0.0, payload_model="speed", bucket_volume=0.0,
                              soil_contact="fade", contact_length_spread=1.0, rate_strip=False, payload_error_affine=())
    old = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in LATER_KEYS}
    assert comparable(dataclasses.asdict(cfg)) == old
    assert comparable(dataclasses.asdict(two_rate_config())) != old  # today's plant is another configuration
    assert worst_case.config_hash(cfg, args) == worst_case.config_hash(cfg, args)
    assert worst_case.config_hash(dataclasses.replace(cfg, soil_ff="plan"), args) != worst_case.config_hash(cfg, args)
    # a configuration saved before session 14 (no soil_contact, contact_length, speed_eps) is its own
    from exjax.config import from_dict, same_as_saved
    saved = json.loads((pathlib.Path(__file__).parents[1] / "docs/results/wc_6obj_1e4_s41_s13.json").read_text())["config"]
    assert "soil_contact" not in saved and same_as_saved(saved, from_dict(saved))
    # one saved in session 14 (the elastic contact at one length for every sample) is spread 1 (A59)
    saved = json.loads((pathlib.Path(__file__).parents[1] / "docs/results/wc_default_1e4_s0_s14.json").read_text())["config"]
    assert saved["soil_contact"] == "elastic" and "contact_length_spread" not in saved
    before_a52_raise = dict(observer_rate_bound_deg=(60.0, 75.0, 300.0),  # session 16 raised the stick's to 100
                            rate_strip=False,  # and session 18 added A61
                            eta_depth_margin=0.2,  # and session 22 raised the envelope's depth margin (A64)
                            accel_bound=(60.0, 60.0, 250.0),  # and session 23 the bucket's |a| and observer bounds (A65)
                            observer_angle_bound_deg=(1.5, 1.5, 5.0),
                            payload_error_affine=())  # and session 28 A68
    assert same_as_saved(saved, two_rate_config(contact_length_spread=1.0, **before_a52_raise))
    assert not same_as_saved(saved, two_rate_config(**before_a52_raise))
    assert not same_as_saved(saved, two_rate_config(contact_length_spread=1.0))


@pytest.mark.parametrize("study", ["worst_case", "falsify", "falsify_report", "tune", "nominal", "reproduce_paper",
                                   "ingredients", "tightness", "report", "screenshots", "merge", "tail_check", "tube_budget",
                                   "zigzag", "zigzag_report"])
def test_every_study_has_help_with_defaults(study, capsys):
    """--help names the study as it is run, shows every option's default, and states the
    run time where the default run takes over a minute."""
    import importlib

    mod = importlib.import_module(f"studies.{study}")
    with pytest.raises(SystemExit) as e:
        mod.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: python -m studies.{study}")
    opts = [ln for ln in text.splitlines() if ln.startswith("  --") and not ln.startswith("  --help")]
    assert text.count("(default:") >= len(opts) - sum("--force" in o or "--resume" in o for o in opts) - 1
    if study in ("worst_case", "falsify", "tune", "reproduce_paper", "ingredients"):
        assert "minute" in text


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


def test_sigterm_while_a_chunk_is_written_waits_for_it(tmp_path, monkeypatch, capsys):
    """A SIGTERM that lands inside the chunk's np.savez stops the run after the chunk is
    saved: exit 130 and the resume message, not a traceback from a half-closed zip (seen in
    CI, session 14), and the chunk written whole."""
    import os
    import signal

    save = np.savez
    sent = []

    def savez_with_term(*a, **k):
        if not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGTERM)
        return save(*a, **k)

    monkeypatch.setattr(np, "savez", savez_with_term)
    out = tmp_path / "o"
    # seed 3 and chunks of 4: ``four``'s batch program, reused in this process (BatchRunner reuse)
    assert run(["--samples", 8, "--chunk", 4, "--seed", 3, "--config", LITERAL, "--integration-check", 0,
                "--out", out]) == 130
    assert "rerun with --resume" in capsys.readouterr().err
    chunks = list((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 1 and len(np.load(chunks[0])["index"]) == 4


def _signal_when(cmd, env, ready, sig, poll_s, delay_s=0.0):
    """Start ``cmd`` in the repository, send ``sig`` ``delay_s`` after ``ready()`` holds (or after
    120 s, or when it has ended), and return (exit code, stderr)."""
    import subprocess
    import time

    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         cwd=pathlib.Path(__file__).parents[1])
    try:
        deadline = time.time() + 120
        while not ready() and time.time() < deadline and p.poll() is None:
            time.sleep(poll_s)
        time.sleep(delay_s)
        p.send_signal(sig)
        err = p.communicate(timeout=60)[1]
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, err


def test_sigterm_keeps_the_saved_chunks_and_resume_finishes(tmp_path):
    """SIGTERM (a batch system's time limit) stops a run like Ctrl-C: exit 130, the saved
    chunks kept, a message naming --resume; the resumed run covers every sample."""
    import os
    import signal
    import sys

    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "studies.worst_case", "--samples", "400", "--chunk", "4", "--seed", "3",
           "--config", str(LITERAL), "--integration-check", "0", "--out", str(out)]
    # this process's devices and four's seed and chunk: the batch program is the ``four`` fixture's, found in
    # the cache (the seed's key is a constant of the program: with another seed it was compiled again)
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={len(jax.local_devices())}")
    rc, err = _signal_when(cmd, env, lambda: len(list((out / "chunks").glob("chunk_*.npz"))) >= 2, signal.SIGTERM, 0.2)
    assert rc == 130, err[-500:]
    assert "rerun with --resume" in err
    kept = len(list((out / "chunks").glob("chunk_*.npz")))
    assert 2 <= kept < 100 and not (out / "summary.json").exists()
    assert run(["--samples", 400, "--chunk", 4, "--seed", 3, "--config", LITERAL, "--integration-check", 0, "--out", out,
                "--resume"]) == 0  # four's program, reused in this process
    assert json.loads((out / "summary.json").read_text())["samples"] == 400


@pytest.mark.parametrize("delay_s", [0.0, 1.5])
def test_ctrl_c_during_the_build_exits_130_without_a_traceback(tmp_path, delay_s):
    """Ctrl-C before the run's own handler is in place (the model's build, the compilations)
    gets one line and exit 130, not a traceback (it was KeyboardInterrupt's, exit -2). The
    signal is sent once the run's chunk folder is written, just before the build, and again
    1.5 s into it: there, before ``_cli.exit_process``, the interpreter's teardown after the
    interrupt crashed with SIGSEGV in about a third of the tries (exit -11, session 32)."""
    import os
    import signal
    import sys

    out = tmp_path / "o"
    argv = ["worst_case", "--samples", "4", "--config", str(LITERAL), "--out", str(out)]
    # Python's own Ctrl-C handler in the child even where this process ignores SIGINT (a background job)
    cmd = [sys.executable, "-c", "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
           f"sys.argv = {argv!r}; runpy.run_module('studies.worst_case', run_name='__main__')"]
    rc, err = _signal_when(cmd, dict(os.environ, EXJAX_CACHE="off"), (out / "chunks" / "meta.json").exists,
                           signal.SIGINT, 0.05, delay_s)
    assert rc == 130, err[-500:]
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("interrupted"), err[-500:]


def test_an_interrupt_lost_in_a_gc_callback_is_raised_at_the_next_checkpoint(capsys, monkeypatch):
    """A KeyboardInterrupt can be lost before the study sees it: JAX's tracing swallows it in bare
    ``except:`` clauses, and one raised inside a garbage-collector callback (JAX's
    ``_xla_gc_callback`` runs at every collection) is printed and dropped (jax-ml/jax#18246); in a
    CI run (session 32) the study went on through its build and run and the Ctrl-C test timed
    out. This reproduces the second way. run_cli's handler flags the interrupt before raising it,
    so the study's next ``checkpoint`` raises it: exit 130, and nothing after the checkpoint runs."""
    import gc
    import signal
    import sys
    import threading

    from studies import _cli

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")

    def lossy(phase, info):
        if phase == "start":
            signal.raise_signal(signal.SIGINT)  # its handler runs here, inside the callback

    reached, dropped = [], []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))

    def study(argv):
        gc.callbacks.append(lossy)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(lossy)
        reached.append("past the lost interrupt")  # where the CI run went on
        _cli.checkpoint()
        reached.append("past the checkpoint")
        return 0

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        assert _cli.run_cli(study, []) == 130
    finally:
        signal.signal(signal.SIGINT, old)
    assert dropped == [KeyboardInterrupt] and reached == ["past the lost interrupt"]  # dropped, then raised
    assert capsys.readouterr().err.startswith("interrupted")
    assert signal.getsignal(signal.SIGINT) is old  # run_cli restored the handler


def _busy(seconds):
    """Work in Python for ``seconds`` (a repeat can land in it, as in a study's loop)."""
    import time

    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        time.sleep(0.01)


def _lose_a_ctrl_c():
    """Ctrl-C, its KeyboardInterrupt swallowed by a bare ``except``, as JAX's tracing does."""
    import signal

    try:
        signal.raise_signal(signal.SIGINT)
    except:  # noqa: E722
        pass


def test_a_lost_interrupt_is_raised_again_in_a_study_without_checkpoints(capsys):
    """Most studies call no ``checkpoint``: an interrupt whose raise was swallowed (here by a bare
    ``except``, as JAX's tracing does) is raised again by run_cli's repeater within REPEAT_S
    seconds until an ``except KeyboardInterrupt`` sees it. Without the repeater this study runs
    its 10 s and returns 0. A study that sees its interrupt (``interrupt_seen``) and goes on to
    save its work is not interrupted again."""
    import signal
    import threading
    import time

    from studies import _cli, _signals

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")
    reached = []

    def lossy(argv):
        _lose_a_ctrl_c()
        reached.append("past the lost interrupt")
        _busy(10.0)
        reached.append("finished")
        return 0

    def saving(argv):
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            _cli.interrupt_seen()
            _busy(2.5 * _signals.REPEAT_S)  # writing what is done
            reached.append("saved")
        return 130

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        t0 = time.monotonic()
        assert _cli.run_cli(lossy, []) == 130
        took = time.monotonic() - t0
        assert _cli.run_cli(saving, []) == 130
    finally:
        signal.signal(signal.SIGINT, old)
    assert reached == ["past the lost interrupt", "saved"] and took < 3 * _signals.REPEAT_S
    assert capsys.readouterr().err.strip() == "interrupted"
    time.sleep(_signals.REPEAT_S + 0.3)  # the repeaters stop when run_cli returns
    assert not [t for t in threading.enumerate() if t.name == "exjax-interrupt" and t.is_alive()]


def test_an_interrupt_lost_while_the_study_imported_ends_it_before_it_starts(capsys):
    """``import studies`` flags Ctrl-C before jax imports (``_signals.flag_interrupts``: checked in
    a fresh interpreter); one whose raise Python then dropped (in jax's garbage-collector callback:
    a study ran to its end in 2 of 10 tries 0.5-0.8 s after its start, session 33) ends the study in
    run_cli, before it runs. A Ctrl-C that someone else handled (a REPL, a notebook) does not."""
    import signal
    import subprocess
    import sys
    import types

    import studies
    from studies import _cli, _signals

    code = ("import signal; signal.signal(signal.SIGINT, signal.default_int_handler); import studies; "
            "assert signal.getsignal(signal.SIGINT) is studies._signals._on_interrupt")
    root = pathlib.Path(__file__).resolve().parents[1]
    assert subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True).returncode == 0
    ran = []
    _signals._arrived(signal.SIGINT)  # what _on_interrupt does before its raise, here dropped:
    studies._flagged_interrupt_unraisable(types.SimpleNamespace(exc_type=KeyboardInterrupt))
    assert capsys.readouterr().err == ""  # no traceback printed for it
    assert _cli.run_cli(lambda argv: ran.append(1) or 0, []) == 130
    assert ran == [] and capsys.readouterr().err.strip() == "interrupted"
    assert _cli.run_cli(lambda argv: ran.append(1) or 0, []) == 0 and ran == [1]  # the next study runs
    _signals._arrived(signal.SIGINT)  # raised and handled elsewhere: flagged, not dropped
    assert _cli.run_cli(lambda argv: ran.append(2) or 0, []) == 0 and ran == [1, 2]


def test_an_interrupt_while_an_extension_imports_is_raised_after_it(monkeypatch):
    """Ctrl-C while a module imports is flagged and raised once no import runs: raised inside
    jaxlib's initialiser it aborted the process (std::terminate, exit -6), inside numpy's it became
    an ImportError with a traceback (session 33, SIGINT 0.1-0.15 s into a study). A stand-in
    module marked as initialising, as importlib marks one."""
    import signal
    import sys
    import threading
    import time
    import types

    from studies import _signals

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")
    spec = types.SimpleNamespace(_initializing=True)
    monkeypatch.setitem(sys.modules, "exjax_stand_in_ext", types.SimpleNamespace(__spec__=spec))
    old = signal.signal(signal.SIGINT, _signals._on_interrupt)
    try:
        try:
            _signals._on_interrupt(signal.SIGINT, None)  # the signal, during the import: not raised
        except KeyboardInterrupt:
            pytest.fail("raised during the extension's import")
        assert _signals._flagged[0] and _signals._deferred[0]
        raised = None
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < 3.0:
                time.sleep(0.01)
                if time.monotonic() - t0 > 0.3:
                    spec._initializing = False  # the import finishes
        except KeyboardInterrupt:
            raised = time.monotonic() - t0
    finally:
        _signals._deferred[0] = False  # cancel a raise still waiting (a failure above): it would stop pytest
        spec._initializing = False
        if _signals._deferred[1] is not None:
            _signals._deferred[1].join(timeout=5.0)
        signal.signal(signal.SIGINT, old)
        _signals.end_run(None)
    assert raised is not None and 0.3 <= raised < 1.5


def test_the_repeater_never_outlives_run_cli_nor_cuts_a_cleanup(capsys, monkeypatch):
    """Races of the repeater (found in review, session 33), each window widened by a repeater
    that takes 0.3 s inside its lock before its call reaches the main thread: (i) a study that
    swallowed its interrupt returns while a repeat is on its way: nothing reaches run_cli's
    caller, and the handler and the state are restored; (ii) a study that sees its interrupt
    (``interrupt_seen``) and saves for 0.5 s is not cut short by a repeat sent just before; (iii)
    a second Ctrl-C lost during that saving is raised again (the repeater runs until run_cli ends)."""
    import _thread
    import signal
    import threading
    import time

    from studies import _cli, _signals

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")
    real = _thread.interrupt_main
    monkeypatch.setattr(_thread, "interrupt_main", lambda signum: (time.sleep(0.3), real(signum)))
    done = []

    def lost(argv):
        _lose_a_ctrl_c()
        _busy(1.1)  # returns while the repeat is on its way (1.0-1.3 s)
        return 0

    def cleanup(argv, second=False, save_s=0.5):
        try:
            _lose_a_ctrl_c()
            _busy(1.1)
            _cli.checkpoint()  # worst_case's shape: raised here, seen, then its work saved
        except KeyboardInterrupt:
            _cli.interrupt_seen()
            _busy(save_s)
            done.append("saved")
            if second:
                _lose_a_ctrl_c()
                _busy(8.0)
                done.append("ran on")
            return 130

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        rc = _cli.run_cli(lost, [])
        _busy(1.0)  # a repeat that outlived run_cli would raise here, in its caller
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler and _signals._run[0] is None
        assert _cli.run_cli(cleanup, []) == 130 and done == ["saved"]
        t0 = time.monotonic()
        # saving past the repeater's tick at 2 s, where it sees the first one seen (it must run on)
        assert _cli.run_cli(lambda argv: cleanup(argv, second=True, save_s=1.5), []) == 130
        took = time.monotonic() - t0  # the second at 2.6 s, repeated at the tick at 3 s (+ 0.3)
    finally:
        signal.signal(signal.SIGINT, old)
    assert rc in (0, 130) and done == ["saved", "saved"] and took < 6.0


def test_sigterm_ends_any_study_as_ctrl_c_does(capsys):
    """SIGTERM (a batch system's time limit) reaches every study as Ctrl-C does, so one that saves
    its finished work on KeyboardInterrupt (falsify, tune) does so on SIGTERM too: one line, exit
    130, and SIGTERM's default action back afterwards."""
    import signal
    import threading

    from studies import _cli

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")
    saved = []

    def study(argv):
        try:
            signal.raise_signal(signal.SIGTERM)
        except KeyboardInterrupt:
            _cli.interrupt_seen()
            saved.append("finished entries written")
            return 130
        return 0

    old = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        assert _cli.run_cli(study, []) == 130 and saved == ["finished entries written"]
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, old)


def test_an_interrupt_after_the_run_says_how_to_finish(capsys):
    """An interrupt after worst_case's chunks are all saved (the summary, the searches, the
    report) names --resume, which finishes from the saved chunks; a new study starts silent."""
    from studies import _cli

    def study(argv):
        _cli.on_interrupt_say("every sample is saved in D; rerun with --resume --out D for the summary")
        raise KeyboardInterrupt

    assert _cli.run_cli(study, []) == 130
    assert capsys.readouterr().err.strip() == \
        "interrupted: every sample is saved in D; rerun with --resume --out D for the summary"

    def other(argv):
        raise KeyboardInterrupt

    assert _cli.run_cli(other, []) == 130
    assert capsys.readouterr().err.strip() == "interrupted"


@pytest.mark.slow
def test_zigzag_study_tells_the_relay_from_the_fix(tmp_path):
    """studies.zigzag on the default run's worst bucket sample: the baseline's bucket error
    changes sign at most control steps in the cut, the plan-direction soil estimate
    removes it, and the page says so first."""
    from studies import zigzag

    out = tmp_path / "z"
    assert run_cli(zigzag.main, ["--variants", "baseline", "soil_ff_plan", "--indices", "3969", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    base, fix = (s["variants"][k]["samples"]["3969"] for k in ("baseline", "soil_ff_plan"))
    assert base["error_sign_changes_cut"] > 10 and 3 < base["dominant_hz"] < 6
    assert fix["error_sign_changes_cut"] <= 3 and s["removed_by"] == ["soil_ff_plan"]
    html = (out / "report.html").read_text()
    assert html.index("removed by: soil_ff_plan") < html.index("Variants")


def test_paper_gap_rows_change_one_thing_each():
    """studies.paper_gap's rows: valid configurations, each differing from the zero-initial-
    error limited row in the fields its text names (no row silently changes more)."""
    import dataclasses

    from studies.paper_gap import LIMITED, variants
    from studies.worst_case import load_config

    base = load_config(LIMITED)
    rows = variants(base)
    assert len({n for n, _, _ in rows}) == len(rows)
    ref = dataclasses.asdict(rows[1][2])  # "paper initial"
    assert ref["init_error_sample_scale"] == 0.0 and dataclasses.asdict(rows[0][2]) == dataclasses.asdict(base)
    expected = {"no limits": {"torque_limit", "torque_excess_bound"}, "limits x 1.5": {"torque_limit"},
                "noise 0.1": {"noise_deg"}, "noise 0.02": {"noise_deg"}, "soil known": {"sample_range_scale"},
                "soil known, noise 0.02": {"sample_range_scale", "noise_deg"}, "bucket gains x 4": {"kp", "kv"},
                "gains / 2": {"kp", "kv"}, "inner 2 ms": {"n_sub", "plant_steps"}, "soil_ff plan": {"soil_ff"},
                "fade 0.3 m/s": {"comp_speed_eps"}}
    for name, _, cfg in rows[2:]:
        cfg.validate()
        changed = {k for k, v in dataclasses.asdict(cfg).items() if v != ref[k]}
        assert changed == expected[name], name


def test_adversarial_verdict_names_what_broke():
    """As for the random samples: a bound broken in a searched realisation makes the guarantee
    NOT held, whether or not a premise also broke there (counted apart); a premise broken
    with no bound broken, not claimed; a random verdict that already was not 'held' is kept;
    the text never starts 'guarantee held' once the search broke anything."""
    import numpy as np

    from studies.adversarial import adversarial_verdict

    def run(broken, bad, random_held=True):
        summary = dict(guarantee_held=random_held, violations_found=False, samples=100,
                       verdict="guarantee held: ..." if random_held else "guarantee not claimed: random premises")
        facts = dict(containment_violations=3, cost_violations=0, eta_violations=2, tube_violations=0, failed_samples=0,
                     assumptions=dict(samples_any_broken=int(np.sum(broken)), samples_accel_above_stated=int(np.sum(broken))))
        adversarial_verdict(summary, facts, np.asarray(broken), np.asarray(bad), len(broken))
        return summary

    s = run([False, True], [True, False])
    assert s["verdict"].startswith("guarantee NOT held: 1 of 2") and "every premise held in them" in s["verdict"]
    assert not s["guarantee_held"] and s["violations_found"]
    s = run([True, False], [True, False])
    assert s["verdict"].startswith("guarantee NOT held: 1 of 2") and "1 of them also broke a premise" in s["verdict"]
    s = run([True, False], [False, False])
    assert s["verdict"].startswith("guarantee not claimed: 1 of 2") and not s["violations_found"]
    s = run([True, False], [False, False], random_held=False)
    assert s["verdict"].startswith("guarantee not claimed: random premises; adversarial search: 1 of 2")
    s = run([False, False], [False, False])
    assert s["verdict"] == "guarantee held: ..." and s["guarantee_held"]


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


def test_searches_of_several_objectives_are_pooled(monkeypatch):
    """worst_case --adversarial-objective A B: K realisations per objective, their reductions
    and realisations concatenated in order, the simulation counts summed, each search's
    facts and warnings kept (the searches themselves stubbed: test_falsify_and_adversarial_
    command_lines runs a real one)."""
    from exjax import search
    from exjax.simulate import Sample
    from studies import adversarial

    pools = []

    def fake(model, cfg, spec, key, arrays, k, objective, budget, extra=None):
        pools.append(extra)
        v = float(len(objective)) + (0.5 if extra is not None else 0.0)
        red = dict(finite=np.ones(k, bool), peak_e_sub=np.full((k, 3), v))
        best = Sample(kc=np.full((k, 2), v), rho=np.zeros((k, 2)), noise=np.zeros((k, 1, 1, 3)),
                      x0=np.zeros((k, 3, 2)), mass_scale=np.ones((k, 3)), contact_length=np.full(k, 0.01))
        facts = dict(objective=objective, k=k, budget=budget, sims_used=10.0 * v, grad_cost_sims=v, steps=int(v),
                     start_indices=list(range(k)), starts_searched=k)
        if objective == "boom":
            facts["warning"] = "no gradient step fitted the budget"
        return red, best, facts

    monkeypatch.setattr(search, "adversarial_from", fake)
    red, best, facts = adversarial.search_objectives(None, None, None, None, None, 2, ["bucket", "boom"], 50)
    np.testing.assert_array_equal(red["peak_e_sub"][:, 0], [6, 6, 4, 4])
    np.testing.assert_array_equal(np.asarray(best.kc)[:, 0], [6, 6, 4, 4])
    assert facts["k"] == 4 and facts["k_per_objective"] == 2 and facts["objectives"] == ["bucket", "boom"]
    assert facts["sims_used"] == 100.0 and facts["grad_cost_sims"] == 6 and facts["steps"] == 4
    assert set(facts["per_objective"]) == {"bucket", "boom"} and facts["warning"].startswith("boom: ")
    assert pools == [None, None] and facts["rounds"] == 1 and facts["first_round_searched"].all()
    # --adversarial-rounds 2: each objective again, from everything found so far (its rows in order)
    pools.clear()
    red, best, facts = adversarial.search_objectives(None, None, None, None, None, 2, ["bucket", "boom"], 50,
                                                     rounds=2)
    np.testing.assert_array_equal(red["peak_e_sub"][:, 0], [6, 6, 4, 4, 6.5, 6.5, 4.5, 4.5])
    assert pools[:2] == [None, None] and [len(p[0]["peak_e_sub"]) for p in pools[2:]] == [4, 6]
    np.testing.assert_array_equal(np.asarray(pools[3][1].kc)[:, 0], [6, 6, 4, 4, 6.5, 6.5])
    assert list(facts["per_objective"]) == ["bucket", "boom", "bucket (round 2)", "boom (round 2)"]
    np.testing.assert_array_equal(facts["first_round_searched"], [True] * 4 + [False] * 4)
    assert facts["k"] == 8 and facts["rounds"] == 2


def test_tightness_over_premise_keeping_realisations_is_reported_apart():
    """Where searched realisations broke a premise (the bounds are not claimed for them), the report
    gives the ratios over those that kept every premise beside the table; with none broken, nothing."""
    from studies.report_parts import _premises_held_text

    assert _premises_held_text(None) == "" and _premises_held_text({}) == ""
    th = dict(apriori_ratio=dict(boom=9.795, stick=20.68, bucket=9.77),
              edot_halfwidth_ratio=dict(boom=2.111, stick=3.906, bucket=2.406),
              eta_halfwidth_ratio=dict(boom=3.947, stick=None, bucket=8.237))  # a joint without a value: left out
    text = _premises_held_text(th)
    assert "apriori_ratio 9.79 / 20.7 / 9.77" in text and "edot_halfwidth_ratio 2.11 / 3.91 / 2.41" in text
    assert "eta_halfwidth_ratio" not in text.replace("edot_halfwidth_ratio", "")
