"""The command lines' bad input (one line, exit 2, nothing computed), the shipped configurations, --help."""
import json
import pathlib

import numpy as np
import pytest

from studies import worst_case

from conftest import LITERAL, run_worst_case as run

ELASTIC = "structure = 'two_rate'\nn_sub = 100\nsoil_contact = 'elastic'"  # a valid elastic-contact base
STRUCTURED = "structure = 'two_rate'\neta_method = 'structured'"  # valid alone


@pytest.mark.parametrize("args", [
    ["--samples", "0"], ["--samples", "-5"], ["--samples", "abc"], ["--controller", "lqr"],
    ["--config", "/nonexistent.toml"], ["--dtype", "float16"], ["--chunk", "0"],
    ["--coordinator", "127.0.0.1:1"], ["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"],
    ["--distributed", "--shard", "0/2"], ["--num-processes", "0"],
    ["--config", "configs/literal.toml", "--adversarial", "1", "--adversarial-objective", "worst_noise"],
    ["--adversarial-rounds", "2"], ["--adversarial", "1", "--adversarial-rounds", "0"],
    # a folder for a file (it was IsADirectoryError's traceback)
    ["--config", str(pathlib.Path(__file__).parents[1] / "configs")],
    ["--gains", str(pathlib.Path(__file__).parents[1] / "configs")],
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
                                  # A68 is the derived/structured methods' premise
                                  "payload_error_affine = [0.5, 100.0]",
                                  *(f"{STRUCTURED}\npayload_error_affine = {v}"
                                    for v in ("[0.5]", "[0.5, 0.0]", "[nan, 100.0]", "[-0.1, 100.0]", "['a', 1.0]"))])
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
             payload_cap_violations=np.zeros(n, int), payload_error_violations=np.zeros(n, int),
             max_observer_err=np.zeros((n, 2, 3)),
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


def test_every_config_field_has_a_topic_and_unit():
    import dataclasses

    from exjax.config import Config
    from exjax.config_fields import FIELD_INFO

    assert set(FIELD_INFO) == {f.name for f in dataclasses.fields(Config)}
    assert all(len(v) == 3 and v[0] and v[2] for v in FIELD_INFO.values())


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
    # the default before A54, A55, A58, A59, A61, A68 and A71
    cfg = dataclasses.replace(two_rate_config(), payload_speed_bound=0.0, payload_model="speed", bucket_volume=0.0,
                              soil_contact="fade", contact_length_spread=1.0, rate_strip=False, payload_error_affine=(),
                              soil_shift=False)
    old = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in LATER_KEYS}
    assert comparable(dataclasses.asdict(cfg)) == old
    assert comparable(dataclasses.asdict(two_rate_config())) != old  # today's plant is another configuration
    assert worst_case.config_hash(cfg, args) == worst_case.config_hash(cfg, args)
    assert worst_case.config_hash(dataclasses.replace(cfg, soil_ff="plan"), args) != worst_case.config_hash(cfg, args)
    # a configuration saved before session 14 (no soil_contact, contact_length, speed_eps) is its own
    from exjax.config import from_dict, same_as_saved
    results = pathlib.Path(__file__).parents[1] / "docs" / "results"
    saved = json.loads((results / "wc_6obj_1e4_s41_s13.json").read_text())["config"]
    assert "soil_contact" not in saved and same_as_saved(saved, from_dict(saved))
    # one saved in session 14 (the elastic contact at one length for every sample) is spread 1 (A59)
    saved = json.loads((results / "wc_default_1e4_s0_s14.json").read_text())["config"]
    assert saved["soil_contact"] == "elastic" and "contact_length_spread" not in saved
    before_a52_raise = dict(observer_rate_bound_deg=(60.0, 75.0, 300.0),  # session 16 raised the stick's to 100
                            rate_strip=False,  # and session 18 added A61
                            eta_depth_margin=0.2,  # and session 22 raised the envelope's depth margin (A64)
                            # and session 23 the bucket's |a| and observer bounds (A65)
                            accel_bound=(60.0, 60.0, 250.0),
                            observer_angle_bound_deg=(1.5, 1.5, 5.0),
                            payload_error_affine=(),  # and session 28 A68
                            soil_shift=False)  # and session 37 A71
    assert same_as_saved(saved, two_rate_config(contact_length_spread=1.0, **before_a52_raise))
    assert not same_as_saved(saved, two_rate_config(**before_a52_raise))
    assert not same_as_saved(saved, two_rate_config(contact_length_spread=1.0))


@pytest.mark.parametrize("study", ["worst_case", "falsify", "falsify_report", "tune", "nominal", "reproduce_paper",
                                   "ingredients", "tightness", "report", "screenshots", "merge", "tail_check",
                                   "tube_budget", "zigzag", "zigzag_report"])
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
