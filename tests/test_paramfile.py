"""Parameter files (``mmpt tune``'s output, ``--params FILE``): round trip,
strict checking, applied over a scenario's own planner table."""

from __future__ import annotations

import tomllib

import pytest

from mmpt_jax import cli
from mmpt_jax.planner.params import Params
from mmpt_jax.sim import paramfile, scenario
from mmpt_jax.sim.tomlcheck import ScenarioError


def test_round_trip_and_apply(tmp_path):
    values = {"k_s": 0.061, "dvb_w_u": 0.42, "F_max": 3.0}
    text = paramfile.dumps(values, {"written_by": 'mmpt tune "x"', "iterations": 3})
    assert list(tomllib.loads(text)["planner"]) == [k for k in Params.names() if k in values]
    path = tmp_path / "p.toml"
    path.write_text(text)
    assert paramfile.load(path) == values
    sc = scenario.paper_scenario().replace(planner={"k_s": 0.07, "k_e": 0.03})
    out = paramfile.apply(sc, paramfile.load(path))
    assert out.planner == {"k_s": 0.061, "k_e": 0.03, "dvb_w_u": 0.42, "F_max": 3.0}
    assert float(scenario.scenario_params(out).k_s) == pytest.approx(0.061)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("[planner]\nk_q = 1.0\n", "planner.k_q: unknown key (did you mean 'k_s'"),
        ("[planner]\nhorizon = 8\n", "planner.horizon: a static dimension"),
        ("[planner]\nk_s = -1.0\n", "planner.k_s: must be in [0, 10], got -1.0"),
        ("[planner]\nk_s = 'big'\n", "planner.k_s: must be a number"),
        ("[weights]\nk_s = 1.0\n", "weights: unknown key"),
        ("k_s = ", "not valid TOML"),
    ],
)
def test_bad_files_are_one_line(tmp_path, capsys, text, expected):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as e:
        paramfile.load(path)
    assert expected in str(e.value) and str(path) in str(e.value)
    code = cli.main(["simulate", "--params", str(path), "--no-pictures"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and expected in err


def test_values_that_break_the_scenario_are_refused(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("[planner]\nkappa = 1.5\n")
    with pytest.raises(ScenarioError, match="kappa"):
        paramfile.apply(scenario.paper_scenario(), paramfile.load(path), str(path))
