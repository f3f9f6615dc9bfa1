"""The studies' parts that need no run of their own: the zigzag page, the paper-gap rows, the
adversarial verdict, pooled searches, the tightness over premise-keeping realisations."""
import json

import numpy as np
import pytest

from studies._cli import run_cli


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
                     assumptions=dict(samples_any_broken=int(np.sum(broken)),
                                      samples_accel_above_stated=int(np.sum(broken))))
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
