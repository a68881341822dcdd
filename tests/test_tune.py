"""``mmpt tune``: config validation, the parameterisation's constraints, the
closed-loop gradient against central finite differences, a tiny end-to-end run.

The gradient test and the end-to-end run use the same small config
(``tests/tune_small.toml``), so they share one compiled gradient program
(about a minute of XLA compile on 2 CPU cores; the rest is seconds).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.common import devices
from mmpt_jax.experiments.tune import config as tune_config
from mmpt_jax.experiments.tune import loss as tune_loss
from mmpt_jax.experiments.tune import report as tune_report
from mmpt_jax.experiments.tune import run as tune_run
from mmpt_jax.experiments.tune import training as tune_training
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.sim import metrics, paramfile, scenario

SMALL = Path(__file__).parent / "tune_small.toml"
GOOD = """
[scenarios]
base = "paper"
[tune]
parameters = ["dvb_w_u", "k_s"]
"""

BAD = {
    "not_toml": ("[scenarios\n", "not valid TOML"),
    "missing_tune": ('[scenarios]\nbase = "paper"\n', "tune: missing (required)"),
    "unknown_key": (GOOD + "iteration = 3\n", "tune.iteration: unknown key"),
    "not_tunable": (GOOD.replace('"k_s"', '"payload_width"'), "not tunable"),
    "twice": (GOOD.replace('"k_s"', '"dvb_w_u"'), "lists a parameter twice"),
    "empty": (GOOD.replace('"dvb_w_u", "k_s"', ""), "non-empty list"),
    "lr": (GOOD + "learning_rate = -0.1\n", "tune.learning_rate: must be positive"),
    "iterations": (GOOD + "iterations = 1.5\n", "tune.iterations: must be an integer"),
    "base": (GOOD.replace('"paper"', '"nowhere.toml"'), "nowhere.toml: scenario file not found"),
    "count": (GOOD.replace('base = "paper"', 'base = "paper"\ntrain = 0'), "at least 1"),
    "loss_key": (GOOD + "[loss]\ntracking_error = 1.0\n", "loss.tracking_error: unknown key"),
    "loss_neg": (GOOD + "[loss]\nclearance = -1\n", "loss.clearance: must not be negative"),
    "lost_neg": (GOOD + "[loss]\ntarget_lost = -1\n", "loss.target_lost: must not be negative"),
    "lost_slack": (GOOD + "[loss]\nlost_slack = 1.5\n", "loss.lost_slack: must be at most 1"),
    "kappa": (GOOD + "[planner]\nkappa = 1.5\n", "planner.kappa: must be in (0, 1)"),
    "safe": (GOOD + "safe_selection = 1\n", "tune.safe_selection: must be true or false"),
    "qp_gradient": (
        GOOD + 'qp_gradient = "sideways"\n',
        "tune.qp_gradient: must be one of unrolled, implicit, got 'sideways'",
    ),
    "seed": (
        "seed = 4295\n" + GOOD,
        "seed: must be at most 4294 here, so that the environment seeds seed * 1000000 + 200063",
    ),
    "name": ('name = ".."\n' + GOOD, "name: must be a plain folder name"),
    "zero_start": (
        GOOD.replace('"k_s"', '"k_ang"') + "[planner]\nk_ang = 0.0\n",
        "a tuned value must start positive",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_configs_are_one_line_and_exit_2(case, tmp_path, capsys):
    text, expected = BAD[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    assert tune_run.main([str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert expected in err and str(path) in err


def test_qp_gradient_reaches_the_planners_qps(tmp_path):
    """``tune.qp_gradient`` (default implicit) sets ``Dims.qp_gradient``, which the
    planner's DVB and formation settings follow; plain ``Dims`` stay unrolled."""
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    assert tune_config.load_config(path).qp_gradient == "implicit"
    path.write_text(GOOD + 'qp_gradient = "unrolled"\n')
    assert tune_config.load_config(path).qp_gradient == "unrolled"
    for mode, implicit in (("implicit", True), ("unrolled", False)):
        params = Params().with_dims(qp_gradient=mode)
        assert planner.dvb_settings(params).implicit_diff is implicit
        assert planner.formation_settings(params).implicit_diff is implicit
    assert Params().dims.qp_gradient == "unrolled"
    with pytest.raises(ValueError, match="qp_gradient must be one of unrolled, implicit"):
        Params().with_dims(qp_gradient="sideways")


def test_missing_config_file(tmp_path, capsys):
    assert tune_run.main([str(tmp_path / "none.toml")]) == 2
    assert "config file not found" in capsys.readouterr().err


def test_good_config_parses():
    cfg = tune_config.parse_config(tomllib.loads(GOOD), "good")
    assert cfg.parameters == ("dvb_w_u", "k_s") and cfg.counts["test"] == 64


@pytest.mark.parametrize(
    "names", [tune_loss.TUNABLE, ("k_s",), ("k_e",), ("kappa", "delta", "form_w_u")]
)
def test_parameterisation_keeps_constraints(names):
    space = tune_loss.Space(tuple(names))
    p = Params()
    theta0 = space.initial(p)
    back = space.values(theta0, p)
    for n in names:  # theta of the defaults maps back to the defaults
        assert float(back[n]) == pytest.approx(getattr(p, n), rel=1e-5)
    rng = np.random.default_rng(0)
    for _ in range(50):
        theta = theta0 + jnp.asarray(rng.normal(0.0, 3.0, theta0.shape), jnp.float32)
        q = space.apply(theta, p)
        assert float(q.k_s) > float(q.k_e) > 0.0
        assert 0.0 < float(q.kappa) < 1.0
        for n in set(names) & set(tune_loss.POSITIVE):
            assert float(getattr(q, n)) > 0.0


def _metrics(**kw) -> metrics.Metrics:
    """One step's metrics: every field 0 (2 live robots, clearances far), but ``kw``."""
    base = {f.name: jnp.float32(0.0) for f in dataclasses.fields(metrics.Metrics)}
    base |= {k: jnp.float32(5.0) for k in (*metrics.CLEARANCE_KEYS, "target_clearance")}
    base |= {"joint_speed": jnp.zeros(2), "robot_mask": jnp.ones(2, bool)}
    return metrics.Metrics(**(base | kw))


def test_target_lost_term_hand_values_and_gradient():
    w = tune_loss.LossWeights(softness=0.05, lost_slack=0.5, target_lost=5.0)
    d_des = 3.0  # the hinge's edge: 3 + LOST_MARGIN (1) - 0.5 = 3.5 m
    f = lambda d: tune_loss.lost_term(jnp.float32(d), d_des, w)
    assert float(f(3.5)) == pytest.approx(0.05 * np.log(2.0), rel=1e-5)
    assert float(f(4.0)) == pytest.approx(0.05 * (10.0 + np.log1p(np.exp(-10.0))), rel=1e-5)
    assert float(f(3.0)) == pytest.approx(0.05 * np.log1p(np.exp(-10.0)), rel=1e-3)
    assert float(jax.grad(f)(3.5)) == pytest.approx(0.5, rel=1e-5)  # sigmoid(0)
    assert float(jax.grad(f)(5.0)) == pytest.approx(1.0, rel=1e-5)
    # ... and it is in the loss, with its weight: 4 m from the target, tracking 1 m
    near, far = _metrics(target_distance=jnp.float32(3.0)), _metrics(target_distance=4.0)
    terms = tune_loss.step_terms(far, w, d_des)
    assert "target_lost" in tune_loss.TERMS and float(terms["target_lost"]) == float(f(4.0))
    diff = tune_loss.step_loss(far, w, d_des) - tune_loss.step_loss(near, w, d_des)
    assert float(diff) == pytest.approx(5.0 * (float(f(4.0)) - float(f(3.0))), rel=1e-5)
    off = tune_loss.LossWeights(target_lost=0.0)
    assert float(tune_loss.step_loss(far, off, d_des)) == pytest.approx(0.0, abs=1e-9)
    g = jax.grad(lambda d: tune_loss.step_loss(_metrics(target_distance=d), w, d_des))(4.0)
    assert float(g) == pytest.approx(5.0 * float(jax.grad(f)(4.0)), rel=1e-5)


def _small_problem(tmp):
    """training.build of tests/tune_small.toml, with its gradient program (over a
    minute of XLA compile and tracing), the forward loss of ``--gradient-only``
    and its Runner programs compiled by one call each. An AHEAD setup:
    tests/conftest.py runs it in a process of its own while earlier modules'
    tests run."""
    prob = tune_training.build(tune_config.load_config(SMALL))
    theta = np.asarray(prob.space.initial(prob.params))
    rest = (prob.params, prob.batch, prob.keys, prob.weights, prob.space, prob.cfg.steps)
    jax.block_until_ready(tune_loss.loss_and_grad(theta, *rest))
    jax.block_until_ready(tune_loss.forward_loss(theta, *rest))  # --gradient-only's
    tune_training.evaluate(prob, "train", {}, prob.cfg.steps)
    return prob


AHEAD = (_small_problem,)
# The suite's longest setup (the gradient compiles for minutes) starts first, so
# that it is done by the time this module, one of the last, runs (tests/conftest.py).
AHEAD_FIRST = (_small_problem,)


@pytest.fixture(scope="module")
def small(ahead):
    """The setup's problem, its batch back on the host devices: a pickled
    ``jax.Array`` comes back on one device, and the gradient of a batch on one
    device is another program than the one the setup compiled and cached."""
    prob = ahead(_small_problem)
    n = prob.cfg.counts["train"]
    return dataclasses.replace(
        prob, batch=devices.place(prob.batch, n), keys=devices.place(prob.keys, n)
    )


def test_gradient_matches_central_differences(small):
    """The closed-loop gradient (the planner's QPs differentiated implicitly,
    the config's default) against central differences of the loss."""
    prob = small
    assert prob.params.dims.qp_gradient == "implicit"
    theta = np.asarray(prob.space.initial(prob.params))
    rest = (prob.params, prob.batch, prob.keys, prob.weights, prob.space, prob.cfg.steps)
    f = lambda th: tune_loss.loss_and_grad(th, *rest)
    loss, grad = f(theta)
    grad = np.asarray(grad)
    # one program per host device (no collectives inside the closed loop)
    eqns = tune_loss.loss_and_grad.trace(theta, *rest).jaxpr.eqns
    assert [e.primitive.name for e in eqns].count("shard_map") == 1
    assert np.isfinite(float(loss)) and np.all(np.isfinite(grad)) and np.any(grad != 0)
    # Directional derivatives along random directions (the loop is piecewise
    # smooth: clips and active sets, so the step must stay small; float32).
    rng, eps = np.random.default_rng(0), 3e-3
    for _ in range(2):
        v = rng.normal(size=theta.shape).astype(np.float32)
        v /= np.linalg.norm(v)
        fd = (float(f(theta + eps * v)[0]) - float(f(theta - eps * v)[0])) / (2 * eps)
        ad = float(grad @ v)
        assert ad == pytest.approx(fd, rel=0.1, abs=2e-4)


def test_training_loss_is_the_runner_loss(small):
    """The loss rollouts use Runner's world keys (step i: fold_in(key, i)), so the
    training loss of the defaults is the loss of Runner's runs of the same scenarios."""
    prob = small
    theta = prob.space.initial(prob.params)
    rest = (prob.params, prob.batch, prob.keys, prob.weights, prob.space, prob.cfg.steps)
    loss, _ = tune_loss.loss_and_grad(theta, *rest)
    ref = tune_training.evaluate(prob, "train", {}, prob.cfg.steps)["loss"]
    assert float(loss) == pytest.approx(float(np.mean(ref)), rel=1e-4, abs=1e-6)


def test_gradient_only_times_the_forward_pass_beside_the_gradient(small):
    """``mmpt tune --gradient-only``: the gradient and the forward pass of the same
    batch, in this process; both programs give the same loss."""
    out = tune_training.gradient_only(small)
    assert out["finite"] and out["forward_s"] > 0 and out["gradient_s"] > 0
    assert out["gradient_over_forward"] == pytest.approx(out["gradient_s"] / out["forward_s"])
    assert out["forward_loss"] == pytest.approx(out["loss"], rel=1e-6)


def test_tiny_end_to_end_run_writes_a_parameter_file(small, tmp_path, capsys):
    out = tmp_path / "tuned"
    assert tune_run.main([str(SMALL), "--out", str(out), "--no-progress"]) == 0
    assert "held-out loss" in capsys.readouterr().out
    values = paramfile.load(out / "params.toml")
    assert sorted(values) == sorted(small.cfg.parameters)
    paramfile.apply(scenario.paper_scenario(), values)  # --params accepts it
    report = json.loads((out / "report.json").read_text())
    assert set(report["comparison"]) >= {"loss", "success", "collisions", "clearance"}
    assert len(report["test_per_environment"]["after"]["loss"]) == small.cfg.counts["test"]
    for name in ("loss_curve.csv", "loss_curve.png", "report.md"):
        assert (out / name).stat().st_size > 0
    assert "paired diff" in (out / "report.md").read_text()


# --- non-finite values (docs/tuning.md, "Non-finite loss") ----------------------------


def test_nan_clearance_surfaces_in_the_loss():
    """+inf (nothing near) costs nothing and has gradient 0; a NaN clearance is
    not replaced by a far distance: the loss is NaN."""
    w, d_des = tune_loss.LossWeights(), 3.0
    far = tune_loss.step_loss(_metrics(payload_dynamic=jnp.float32(jnp.inf)), w, d_des)
    near = tune_loss.step_loss(_metrics(), w, d_des)
    assert float(far) == float(near)
    g = jax.grad(lambda c: tune_loss.step_loss(_metrics(payload_dynamic=c), w, d_des))
    assert float(g(jnp.float32(jnp.inf))) == 0.0
    nan = _metrics(arm_arm=jnp.float32(jnp.nan))
    assert np.isnan(float(tune_loss.step_terms(nan, w, d_des)["clearance"]))
    assert np.isnan(float(tune_loss.step_loss(nan, w, d_des)))


def test_held_out_success_counts_non_finite_steps():
    steps = [_metrics(tracking_error=jnp.float32(0.1)) for _ in range(3)]
    env = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *steps)
    bad = dataclasses.replace(env, finite=jnp.asarray(env.finite, bool).at[1].set(False))
    good = dataclasses.replace(env, finite=jnp.ones(3, bool))
    m = jax.tree_util.tree_map(lambda *a: jnp.stack(a), good, bad)
    out = tune_report.per_environment(m, tune_loss.LossWeights(), np.array([3.0, 3.0]))
    assert out["success"].tolist() == [1.0, 0.0]


def _fake_problem():
    cfg = tune_config.load_config(SMALL)
    params = scenario.scenario_params(cfg.base).as_arrays()
    space = tune_loss.Space(cfg.parameters)
    return tune_training.Problem(
        cfg, None, params, space, tune_loss.LossWeights(), None, None, None
    )


def _fake_runs(monkeypatch, train_loss=0.5, val_loss=0.5, grad=0.0):
    def loss_and_grad(theta, *args, **kw):
        return jnp.float32(train_loss), jnp.full_like(jnp.asarray(theta), grad)

    def evaluate(prob, split, overrides, steps):
        out = {"loss": np.full(2, val_loss), "collisions": np.zeros(2)}
        return out | {f"term.{k}": np.zeros(2) for k in tune_loss.TERMS}

    monkeypatch.setattr(tune_loss, "loss_and_grad", loss_and_grad)
    monkeypatch.setattr(tune_training, "evaluate", evaluate)
    monkeypatch.setattr(tune_training, "memory_problem", lambda prob: None)  # no arrays


def test_training_stops_at_a_non_finite_loss_or_gradient(monkeypatch):
    """The training batch and keys are fixed: the same theta would give the
    same NaN again, so the run stops at once (no skipped step, no NaN update)."""
    prob = _fake_problem()
    _fake_runs(monkeypatch)
    result = tune_training.train(prob, progress=False)  # finite: the loop runs to its end
    assert len(result["history"]) == prob.cfg.iterations + 1
    assert result["nonfinite_steps"] == 0
    _fake_runs(monkeypatch, train_loss=float("nan"))
    with pytest.raises(tune_training.NonFiniteLoss, match="training loss is nan at iteration 1"):
        tune_training.train(prob, progress=False)
    _fake_runs(monkeypatch, grad=float("inf"))
    with pytest.raises(tune_training.NonFiniteLoss, match=r"7 of 7 gradient entries not finite"):
        tune_training.train(prob, progress=False)
    _fake_runs(monkeypatch, val_loss=float("nan"))
    with pytest.raises(tune_training.NonFiniteLoss, match="validation loss is nan at iteration 0"):
        tune_training.train(prob, progress=False)


def test_non_finite_loss_is_one_line_and_exit_2(monkeypatch, tmp_path, capsys):
    _fake_runs(monkeypatch, train_loss=float("nan"))
    monkeypatch.setattr(tune_training, "build", lambda cfg: _fake_problem())
    out = tmp_path / "tuned"
    assert tune_run.main([str(SMALL), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mmpt tune: error: the training loss is nan")
    assert not out.exists() or not any(out.iterdir())  # nothing written
