"""The probes that take a --suite (ranking_accuracy, dynamics_data, occlusion_tracking) run its
episodes with the suite's camera occlusion and success rule (benchmarks.common
.suite_run_settings), their command-line options replacing them with one printed line."""

import pytest

import benchmarks.dynamics_data as dd
import benchmarks.occlusion_tracking as ot
import benchmarks.ranking_accuracy as ra

HIDDEN = {"occlusion": "after_contact", "occlusion_steps": None}


class _Stop(Exception):
    """Raised by the spy once an episode's env and rule are recorded (no episode runs)."""


def _stop_at_the_episode(monkeypatch, module) -> list[dict]:
    """Replace ``module.run_episode`` by a spy that records the env's occlusion mode and the
    success rule it was called with, then stops the run."""
    seen: list[dict] = []

    def spy(env, ctrl, **kw):
        seen.append({"occlusion": env.unwrapped.occlusion.mode, "rule": kw["success_rule"]})
        raise _Stop

    monkeypatch.setattr(module, "run_episode", spy)
    return seen


def test_ranking_accuracy_runs_the_suites_occlusion_and_rule(monkeypatch):
    seen = _stop_at_the_episode(monkeypatch, ra)
    cfg = ra.RankingConfig(models=["oracle-blind"], suite="turn-occluded", episodes=1,
                           workers=1, sets=["diverse"])  # fmt: skip
    with pytest.raises(_Stop):
        ra.run(cfg)
    assert seen == [{"occlusion": "after_contact", "rule": "final"}]
    seen.clear()
    with pytest.raises(_Stop):
        ra.run(ra.RankingConfig(models=["oracle-blind"], episodes=1, workers=1, sets=["diverse"]))
    assert seen == [{"occlusion": "none", "rule": "reached"}]  # turn, as before


def test_dynamics_data_runs_the_suites_occlusion_and_rule_and_keys_its_folder(
    tmp_path, monkeypatch, capsys
):
    def cfg(out="d", **kw):
        return dd.DynamicsDataConfig(out=tmp_path / out, beliefs=[], episodes=1, workers=1, **kw)

    occluded = cfg(suite="turn-occluded")
    assert occluded.settings() == (HIDDEN, "final", None)
    m = occluded.manifest()
    assert (m["occlusion"], m["success_rule"], "occlusion_steps" in m) == (
        "after_contact", "final", False,
    )  # fmt: skip
    # the camera on is another collection than the suite's own (a folder of one refuses the other)
    on = cfg(suite="turn-occluded", occlusion="none").manifest()
    assert "occlusion" not in on and on["success_rule"] == "final" and on != m
    plain = cfg().manifest()  # turn: no occlusion, reached: left out as before the option
    assert "occlusion" not in plain and "success_rule" not in plain
    seen = _stop_at_the_episode(monkeypatch, dd)
    with pytest.raises(_Stop):
        dd.run(occluded)
    assert seen == [{"occlusion": "after_contact", "rule": "final"}]
    assert "the command line" not in capsys.readouterr().out
    with pytest.raises(_Stop):
        dd.run(cfg("e", suite="turn-occluded", success_rule="reached"))
    assert seen[-1] == {"occlusion": "after_contact", "rule": "reached"}
    assert capsys.readouterr().out.startswith(
        "suite turn-occluded: the command line's success rule reached replaces the suite's final\n"
    )


def test_occlusion_tracking_occludes_a_plain_suite_and_runs_an_occluded_ones(monkeypatch):
    def bench(**kw):
        cfg = ot.TrackingConfig(driver="heuristic", heads=[], episodes=1, workers=1, **kw)
        return cfg, cfg.bench().suite_settings(cfg.suite)

    # turn has no occlusion: the probe hides the camera after contact (its default until now)
    assert bench()[1] == (HIDDEN, "reached", None)
    assert bench(occlusion_steps=5)[1].env_kwargs == {**HIDDEN, "occlusion_steps": 5}
    cfg, settings = bench(suite="turn-occluded")
    assert settings == (HIDDEN, "final", None)
    seen = _stop_at_the_episode(monkeypatch, ot)
    with pytest.raises(_Stop):
        ot.run(cfg)
    assert seen == [{"occlusion": "after_contact", "rule": "final"}]
