"""DAgger, DART and domain-randomised data: what is added, with which labels, from which draws."""

import numpy as np
import pytest

from pimpcs.expert import NMPC, MPCSettings
from pimpcs.expert.data import expert_rollouts
from pimpcs.learn.aggregate import DataSettings, training_draws
from pimpcs.learn.expert_labels import label_rollouts, to_dataset
from pimpcs.simulation.scenarios import Scenario, SplitSettings, draw
from pimpcs.simulation.simulate import SimSettings
from pimpcs.systems.planar_quadrotor import total_thrust
from pimpcs.util.cache import ArtifactCache
from tests.reference import plant_step_numpy

SIM = SimSettings(steps=30)


def _hand_made_rollouts():
    """Two hand-made learner rollouts; the second crashes (y < -crash_depth) at sample 6."""
    T = 12
    t = np.linspace(0.0, 1.0, T + 1)
    a = np.zeros((T + 1, 6))
    a[:, 0], a[:, 1], a[:, 4] = 1.0 - 0.5 * t, 4.0 - 1.0 * t, -1.0
    b = np.zeros((T + 1, 6))
    b[:, 0], b[:, 1], b[:, 2] = -1.0, 3.0 - 0.2 * np.arange(T + 1), 0.05
    b[6:, 1] = -0.8  # crashed: frozen below the ground
    return np.stack([a, b])


def test_labels_are_the_visited_states_with_the_experts_direct_solve(params):
    states = _hand_made_rollouts()
    mpc = MPCSettings()
    lab = label_rollouts(states, params, mpc, SIM, stride=2, budget=None, n_jobs=1, desc="t")
    # exactly the visited samples 0, 2, 4, ... before the end (12 periods) and before the crash
    want = [(0, k) for k in range(0, 12, 2)] + [(1, k) for k in range(0, 6, 2)]
    assert list(zip(lab.episode.tolist(), lab.k.tolist())) == want
    np.testing.assert_array_equal(lab.s, np.array([states[e, k] for e, k in want]))
    # labels: a direct cold-started solve at each state gives the same first correction
    for s, u in zip(lab.s, lab.u_c):
        direct, st = NMPC(params, mpc).solve(s)
        assert st.success
        np.testing.assert_allclose(u, direct, atol=1e-4)
    # successor: the nominal plant (numpy reference integrator) under the expert's action
    sp, _ = plant_step_numpy(lab.s, lab.u_c, params, SIM.substeps)
    np.testing.assert_allclose(lab.s_plus, sp, atol=1e-9)
    assert lab.stats["expert_queries"] == len(want)


def test_budget_caps_the_expert_queries(params):
    lab = label_rollouts(_hand_made_rollouts(), params, MPCSettings(), SIM, 1, 5, 1, "t")
    assert len(lab.s) == 5 and lab.stats["expert_queries"] == 5
    np.testing.assert_array_equal(lab.k, np.arange(5))


def test_added_tuples_get_new_trajectory_indices(params):
    lab = label_rollouts(_hand_made_rollouts(), params, MPCSettings(), SIM, 3, None, 1, "t")
    d = to_dataset([lab], first_traj=7)
    assert set(d.traj.tolist()) == {7, 8}
    np.testing.assert_array_equal(d.k[d.traj == 8], [0, 3])


def test_training_draws_never_meet_the_val_or_test_split(params):
    sc = Scenario(name="wind", wind=(0.2, 0.0), seed=102)
    s0, real = training_draws(
        (sc,), 50, seed=0, stream=1, steps=10, system=params, hull_points=None
    )
    assert s0.shape == (50, 6) and len(real) == 50
    for split, seed in (("val", 0), ("val", 1), ("test", 2)):
        c = draw(sc, split, SplitSettings(50, seed), 10, params)
        assert not (c.s0[:, None, :] == s0[None]).all(-1).any()
    # another round is another draw; the same round the same one
    s1, _ = training_draws((sc,), 50, 0, 2, 10, params, None)
    s1b, _ = training_draws((sc,), 50, 0, 2, 10, params, None)
    assert not np.allclose(s0, s1) and np.array_equal(s1, s1b)
    np.testing.assert_array_equal(real.wind[..., 0], 0.2)


def test_plant_only_draws_drop_sensor_noise_and_delay(params):
    sc = Scenario(name="noise", noise_std=(0.1,) * 6, delay=2)
    _, real = training_draws((sc,), 4, 0, 0, 10, params, None, plant_only=True)
    assert not real.noise.any() and not real.delay.any()


def test_dart_labels_are_clean_while_the_executed_action_is_noisy(params, tmp_path):
    s0 = np.array([[1.0, 4.0, 0.0, 0.0, 0.0, 0.0]])
    mpc = MPCSettings(backend="interpreted")  # no solver compiled into the fresh cache
    r, _, _ = expert_rollouts(
        ArtifactCache(tmp_path), params, mpc, SIM, s0, 1, dart_std=(0.3, 0.3), dart_seed=0
    )
    clean, _, _ = expert_rollouts(ArtifactCache(tmp_path), params, mpc, SIM, s0, 1)
    # the noise changed where the expert went ...
    assert np.abs(r.states[0, 5:, :2] - clean.states[0, 5:, :2]).max() > 1e-3
    # ... and the thrust applied is not what the recorded label commands
    u_label = total_thrust(r.states[0, :-1], r.u_c[0], params)
    assert np.abs(np.clip(u_label, params.u_min, params.u_max) - r.u[0]).max() > 0.05
    # the label at a visited state is the expert's solve there (cold start, same optimum)
    for k in (3, 12):
        direct, _ = NMPC(params, mpc).solve(r.states[0, k])
        np.testing.assert_allclose(r.u_c[0, k], direct, atol=1e-3)


@pytest.mark.parametrize(
    "bad", [{"rounds": -1}, {"filter": "clip"}, {"scenarios": ()}, {"dart_std": (0.1,) * 3}]
)
def test_bad_data_settings_name_the_key(params, bad):
    with pytest.raises(ValueError, match="data"):
        DataSettings(**bad).for_system(params)  # dart_std: 0, 1 or nu = 2 entries


def test_perturbed_expert_data_labels_and_nominal_successors(params, tmp_path):
    from pimpcs.learn.aggregate import perturbed_expert_data

    sim = SimSettings(steps=20)
    sc = Scenario(name="mismatch", param_scale={"m": (0.9, 1.1)}, wind=(0.2, 0.0), seed=3)
    ds = DataSettings(scenarios=("mismatch",), expert_starts=2, dart_std=(0.2, 0.2))
    mpc = MPCSettings(backend="interpreted")  # no solver compiled into the fresh cache
    lab = perturbed_expert_data(ArtifactCache(tmp_path), params, mpc, sim, ds, (sc,), None, 1)
    assert len(lab.s) == 2 * sim.steps and set(lab.episode.tolist()) == {0, 1}
    # the visited states come from the perturbed plant under the noisy actions ...
    sp, _ = plant_step_numpy(lab.s, lab.u_c, params, sim.substeps)
    np.testing.assert_allclose(lab.s_plus, sp, atol=1e-9)  # ... the successors are nominal
    nxt = lab.s[1:][lab.episode[1:] == lab.episode[:-1]]
    assert np.abs(nxt - lab.s_plus[:-1][lab.episode[1:] == lab.episode[:-1]]).max() > 1e-3
    direct, _ = NMPC(params, mpc).solve(lab.s[7])
    np.testing.assert_allclose(lab.u_c[7], direct, atol=1e-3)  # the clean label
