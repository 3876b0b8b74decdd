"""Every config composes and validates (the lightning-hydra-template habit)."""

import dataclasses
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from pimpcs.analysis.table_i import TABLE_I, controller_number
from pimpcs.config import build_spec

CONF = Path(__file__).resolve().parent.parent / "conf"


def _compose(overrides, return_hydra_config=False):
    GlobalHydra.instance().clear()
    with initialize_config_dir(str(CONF)):
        return compose("config", overrides=overrides, return_hydra_config=return_hydra_config)


@pytest.mark.parametrize("no", range(1, 9))
def test_each_table_i_controller(no):
    spec = build_spec(_compose([f"controller=no{no}"]))
    assert controller_number(spec.loss_set.terms, spec.aux.enabled) == no
    assert set(spec.loss_set.terms) == set(TABLE_I[no][0])


def test_default_is_no7_with_papers_settings():
    spec = build_spec(_compose([]))
    assert controller_number(spec.loss_set.terms, spec.aux.enabled) == 7
    ls = spec.loss_set
    assert (ls.w1, ls.w2, ls.w3, ls.w4) == (1.0, 1000.0, 1.0, 100.0)
    assert (spec.train.epochs, spec.train.lr) == (200, 1e-3)
    assert spec.foundation.system.dt_c == 0.05 and spec.foundation.sim.steps == 300
    assert len(spec.foundation.start_states.states()) == 273
    assert spec.eval.test.n == 100 and spec.eval.val.n == 50
    assert spec.eval.test.seed != spec.eval.val.seed
    names = [sc.name for sc in spec.eval.scenarios]
    assert names[:2] == ["nominal", "ood"] and len(names) == 10
    for need in ("wind", "gust", "mismatch", "noise", "rotor_fault", "lag", "delay", "low_fast"):
        assert need in names


def test_every_scenario_composes_alone_and_overrides_apply():
    files = sorted((CONF / "scenario" / "planar_quadrotor").glob("*.yaml"))
    assert len(files) == 16  # the default suite (10) and the harder one (+experiment=harder)
    for f in files:
        spec = build_spec(_compose([f"scenario=[planar_quadrotor/{f.stem}]"]))
        assert [sc.name for sc in spec.eval.scenarios] == [f.stem]
    spec = build_spec(
        _compose(
            [
                "scenario=[planar_quadrotor/wind,planar_quadrotor/nominal]",
                "scenario.wind.wind=[0.3,0]",
            ]
        )
    )
    assert [sc.name for sc in spec.eval.scenarios] == ["wind", "nominal"]
    assert spec.eval.scenarios[0].wind == (0.3, 0.0)


@pytest.mark.parametrize(
    "group", ["loss_set", "aux", "start_states", "data", "expert", "model", "train"]
)
def test_every_option_of_every_group_composes(group):
    for f in sorted((CONF / group).glob("*.yaml")):
        extra = ["aux=box"] if group == "loss_set" else []
        if group == "aux" and f.stem == "none":
            extra = ["loss_set=l1"]
        build_spec(_compose([f"{group}={f.stem}", *extra]))


def test_experiment_and_sweep_configs_compose():
    cfg = _compose(["+experiment=ablation"], return_hydra_config=True)
    assert cfg.hydra.sweeper.params.controller.count("no") == 8
    assert cfg.train.threads == 1
    cfg = _compose(["+sweep=tune"], return_hydra_config=True)
    assert cfg.hydra.sweeper._target_ == "pimpcs.plugins.tuning.sweeper.OptunaSweeper"
    assert "w4" in cfg.hydra.sweeper.search_space
    assert cfg.hydra.sweeper.ensemble is True  # a trial's seeds: one ensemble job
    build_spec(cfg)


def _sweep_jobs(arguments, hydra_overrides=()):
    """The jobs of ``python -m pimpcs <arguments> <hydra_overrides> -m``: the experiment's
    sweeper on the composed config, each as (its overrides, the (controller, seed) of the runs
    it trains); nothing runs."""
    from hydra.utils import get_class
    from omegaconf import OmegaConf

    GlobalHydra.instance().clear()
    with initialize_config_dir(str(CONF)):
        plain = [a for a in arguments if "," not in a.split("=", 1)[1]]  # the sweeps: the jobs'
        sw = compose("config", [*plain, *hydra_overrides], return_hydra_config=True).hydra.sweeper
        kw = {k: v for k, v in OmegaConf.to_container(sw, resolve=True).items() if k != "_target_"}
        sweeper = get_class(sw._target_)(**kw)

        def job_config(job):
            return compose("config", overrides=list(job), return_hydra_config=True)

        def members(job):
            ov = dict(o.split("=", 1) for o in job)
            if "ensemble_seeds" not in ov and "ensemble_controllers" not in ov:
                return [(ov["controller"], int(ov["seed"]))]  # a plain job: that one run
            sp = build_spec(job_config(job))
            ctrls = sp.ensemble_controllers or (ov["controller"],)
            return [(c, s) for c in ctrls for s in sp.ensemble_seeds]

        return [(job, members(job)) for job in sweeper.jobs(arguments, job_config, hydra_overrides)]


def test_the_ablation_sweeps_two_ensemble_jobs_or_a_job_per_run():
    """``+experiment=ablation -m``: Table I's 8 controllers x 10 seeds as 2 stacked ensembles
    (No. 1-5 without the auxiliary set, No. 6-8 with it), each run once;
    ``hydra.sweeper.ensemble=false``: the same 80 runs as 80 jobs; a narrower sweep is merged
    alike; one run without -m is that run alone; DAgger data (seeded) stays one job per run."""
    every = sorted((f"no{c}", s) for c in range(1, 9) for s in range(10))
    jobs = _sweep_jobs(["+experiment=ablation"])
    assert [sorted({c for c, _ in m}) for _, m in jobs] == [
        ["no1", "no2", "no3", "no4", "no5"],
        ["no6", "no7", "no8"],
    ]
    assert sorted(r for _, m in jobs for r in m) == every
    assert all("hydra.sweep.subdir=${hydra.job.num}-ensemble" in job for job, _ in jobs)

    jobs = _sweep_jobs(["+experiment=ablation"], ["hydra.sweeper.ensemble=false"])
    assert len(jobs) == 80 and all(len(m) == 1 for _, m in jobs)
    assert sorted(r for _, m in jobs for r in m) == every

    jobs = _sweep_jobs(["+experiment=ablation", "controller=no1,no7", "seed=0,1"])
    assert [m for _, m in jobs] == [[("no1", 0), ("no1", 1)], [("no7", 0), ("no7", 1)]]
    assert ["ensemble_seeds=[0,1]" in job for job, _ in jobs] == [True, True]
    ((job, m),) = _sweep_jobs(["+experiment=ablation", "controller=no3", "seed=2"])
    assert m == [("no3", 2)] and not any(o.startswith("ensemble") for o in job)  # a plain job

    spec = build_spec(_compose(["+experiment=ablation", "controller=no3", "seed=2"]))
    assert spec.seed == 2 and spec.loss_set.name == "l1_l2_l3_l4"  # without -m: that run alone
    assert not spec.ensemble_seeds and not spec.ensemble_controllers

    jobs = _sweep_jobs(["+experiment=ablation_dagger"])
    assert len(jobs) == 80 and all(len(m) == 1 for _, m in jobs)


def test_experiments_that_name_their_ensembles_keep_them():
    """``ablation_ensemble`` (and the experiments built on it) name their ensembles: its 2
    jobs are those of ``+experiment=ablation -m``, the dose sweeps one ensemble per weight."""
    jobs = _sweep_jobs(["+experiment=ablation_ensemble"])
    assert [sorted({c for c, _ in m}) for _, m in jobs] == [
        ["no1", "no2", "no3", "no4", "no5"],
        ["no6", "no7", "no8"],
    ]
    assert sorted(r for _, m in jobs for r in m) == sorted(
        (f"no{c}", s) for c in range(1, 9) for s in range(10)
    )
    jobs = _sweep_jobs(["+experiment=dose_w2"])
    assert len(jobs) == 9 and all(m == [("no2", s) for s in range(10)] for _, m in jobs)


def test_a_study_trains_each_trial_as_one_ensemble_unless_that_cannot_train_alike():
    """The tuning sweeper's default: one job per trial, its seeds one stacked ensemble; one job
    per seed where the settings or the search space rule ensembles out (seeded data, early
    stopping), which the sweep logs."""
    from types import SimpleNamespace

    from pimpcs.plugins.tuning import OptunaSweeper

    space = {"w2": {"key": "weights.w2", "type": "float", "low": 1, "high": 10}}
    sw = OptunaSweeper(study_name="x", n_trials=1, search_space=space)
    assert sw.ensemble is True
    GlobalHydra.instance().clear()
    with initialize_config_dir(str(CONF)):
        loader = SimpleNamespace(load_sweep_config=lambda _, ov: compose("config", list(ov)))
        sw.hydra_context, sw.config = SimpleNamespace(config_loader=loader), None
        assert sw._no_ensemble(["+sweep=tune"]) is None
        assert "data.robust=True" in sw._no_ensemble(["+sweep=tune", "data=dagger"])
        why = sw._no_ensemble(["+sweep=tune", "train.val_fraction=0.2", "train.patience=3"])
        assert "train.val_fraction=0.2" in why
    vf = {"key": "train.val_fraction", "type": "float", "low": 0.1, "high": 0.3}
    sw = OptunaSweeper(study_name="x", n_trials=1, search_space={**space, "vf": vf})
    assert "train.val_fraction" in sw._no_ensemble(["+sweep=tune"])


def test_the_plugins_entry_points_and_their_config_targets_one_class():
    """pyproject's ``hydra.plugins`` entry points and the sweepers' and launcher's config
    ``_target_`` name the same classes; Hydra looks a plugin up by its class's own
    ``module.name``, so that is what ``_target_`` says."""
    import importlib
    import tomllib

    from hydra.utils import get_class
    from omegaconf import OmegaConf

    from pimpcs.plugins.ensemble_sweeper import EnsembleSweeper
    from pimpcs.plugins.ray_launcher import RayLauncher
    from pimpcs.plugins.search_path import SweepsSearchPath
    from pimpcs.plugins.tuning import OptunaSweeper

    plugins = tomllib.loads((CONF.parent / "pyproject.toml").read_text())["project"][
        "entry-points"
    ]["hydra.plugins"]
    expect = {
        "pimpcs_optuna": OptunaSweeper,
        "pimpcs_ensemble": EnsembleSweeper,
        "pimpcs_ray": RayLauncher,
        "pimpcs_sweeps": SweepsSearchPath,
    }
    assert set(plugins) == set(expect)
    for key, cls in expect.items():
        module, _, name = plugins[key].partition(":")
        assert getattr(importlib.import_module(module), name) is cls
    for overrides, cls in (
        (["+sweep=tune"], OptunaSweeper),
        (["+experiment=ablation"], EnsembleSweeper),
    ):
        target = _compose(overrides, return_hydra_config=True).hydra.sweeper._target_
        assert get_class(target) is cls
        assert target == f"{cls.__module__}.{cls.__name__}"
    launcher = OmegaConf.load(CONF / "hydra" / "launcher" / "pimpcs_ray.yaml")._target_
    assert launcher == f"{RayLauncher.__module__}.{RayLauncher.__name__}"


def test_the_sweeps_are_on_the_search_path_from_any_directory(tmp_path, monkeypatch):
    """``sweeps/`` (a real folder at the top level, the one home of the sweep definitions) is on
    the search path of pimpcs's configs from any working directory, beside a command line's own
    ``hydra.searchpath``; no other config folder gets it."""
    from pimpcs.config import SWEEPS

    assert SWEEPS.is_dir() and not SWEEPS.is_symlink() and SWEEPS.parent == CONF.parent
    assert not (CONF / "sweep").exists()
    assert (SWEEPS / "sweep" / "tune.yaml").is_file()
    monkeypatch.chdir(tmp_path)
    own = tmp_path / "own"
    (own / "experiment").mkdir(parents=True)
    (own / "experiment" / "mine.yaml").write_text("# @package _global_\nseed: 7\n")
    overrides = ["+sweep=tune", "+experiment=mine", f"hydra.searchpath=[file://{own}]"]
    cfg = _compose(overrides, return_hydra_config=True)
    assert cfg.seed == 7 and "w4" in cfg.hydra.sweeper.search_space
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.yaml").write_text("a: 1\n")
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(other), version_base=None):
        # no group sweep there: Hydra takes the override as a plain value
        cfg = compose(config_name="config", overrides=["+sweep=tune"], return_hydra_config=True)
    assert cfg.sweep == "tune" and "search_space" not in cfg.hydra.sweeper


def test_the_default_weights_are_their_declarations():
    """conf/config.yaml repeats the defaults of pimpcs.learn.losses.Weights (Hydra needs the
    keys); the two may not drift apart, nor LossSet's."""
    from pimpcs.learn.losses import LossSet, Weights

    assert dict(_compose([]).weights) == dataclasses.asdict(Weights())
    ls = LossSet("x", ("L1",))
    assert (ls.w1, ls.w2, ls.w3, ls.w4) == dataclasses.astuple(Weights())


def test_every_experiment_composes_and_validates():
    for f in sorted((CONF / "experiment").glob("*.yaml")):
        build_spec(_compose([f"+experiment={f.stem}"]))
    for f in sorted((CONF / "tuned").glob("*.yaml")):  # the exported trials kept
        build_spec(_compose([f"+tuned={f.stem}"]))


def test_data_scenarios_come_from_the_scenario_group_and_bad_names_are_named():
    from pimpcs.config import ConfigError

    spec = build_spec(
        _compose(["data=dagger", "scenario=[planar_quadrotor/nominal]", "data.scenarios=[wind]"])
    )
    assert [s.name for s in spec.data_scenarios] == ["wind"]
    assert spec.data_scenarios[0].wind == (
        0.2,
        0.0,
    )  # conf/scenario/planar_quadrotor/wind.yaml, not selected
    with pytest.raises(ConfigError, match="data.scenarios names 'storm'.*valid"):
        build_spec(_compose(["data=dagger", "data.scenarios=[storm]"]))


def test_paper_regime_expert_has_no_ground_constraint():
    spec = build_spec(_compose(["+experiment=ablation_paper"]))
    assert spec.foundation.expert.state_constraints is False
    assert [s.name for s in spec.eval.scenarios] == ["nominal", "ood"]


def test_paper_forms_are_the_papers_units_and_the_increments_knob_is_named():
    """Loss_forms=paper is the paper exactly (L2 in physical units);
    loss_forms=paper_increments is the former meaning, by name."""
    paper = build_spec(_compose(["loss_forms=paper"]))
    assert paper.loss_set.forms.is_paper and paper.train.l2_scaling == "physical"
    inc = build_spec(_compose(["loss_forms=paper_increments"]))
    assert inc.loss_set.forms.is_paper and inc.train.l2_scaling == "increments"
    assert build_spec(_compose([])).train.l2_scaling == "increments"  # the acting default
    w = build_spec(_compose(["controller=no1w", "loss_forms=paper"]))
    assert w.loss_set.forms.l1 == "jacobian" and w.loss_set.terms == ("L1",)


def test_data_efficiency_draws_each_seeds_own_subset_and_never_stacks_it():
    """Data.subset_seed null -> the run's seed (>= 5 subsets per size),
    one job per run (a stacked ensemble shares one D)."""
    from pimpcs.config import ensemble_refusal

    sp = build_spec(_compose(["+experiment=data_efficiency", "data.trajectories=5", "seed=3"]))
    assert sp.data.subset_seed is None and sp.data.subset_seed_of(sp.seed) == 3
    assert "subset_seed" in ensemble_refusal(sp)
    jobs = _sweep_jobs(["+experiment=data_efficiency", "data.trajectories=5", "seed=0,1,2,3,4",
                        "controller=no1,no2"])  # fmt: skip
    assert sorted(m for _, ms in jobs for m in ms) == [
        (c, s) for c in ("no1", "no2") for s in range(5)
    ]
    assert all(len(ms) == 1 for _, ms in jobs)
    fixed = build_spec(_compose(["+experiment=data_efficiency", "data.subset_seed=0"]))
    assert fixed.data.subset_seed_of(7) == 0


def test_robust_lofo_leaves_one_family_out_per_job():
    """Each job's training scenarios lack exactly one family of the
    recipe's; the test suite is unchanged."""
    from pimpcs.analysis.distribution import HELD_OUT, IN, family, label

    cfg = _compose(["+experiment=robust_lofo"], return_hydra_config=True)
    lists = [x.strip() for x in cfg.hydra.sweeper.params["data.scenarios"].split("],")]
    recipe = set(build_spec(_compose(["+experiment=robust"])).data.scenarios)
    left = []
    for x in lists:
        names = x.strip("[]").split(",")
        sp = build_spec(
            _compose(["+experiment=robust_lofo", f"data.scenarios=[{','.join(names)}]"])
        )
        assert sp.data.robust and set(sp.data.scenarios) < recipe
        (out,) = {family(s) for s in recipe - set(names)}
        left.append(out)
        assert label(next(iter(recipe - set(names))), names) == HELD_OUT
    assert sorted(left) == ["lag", "low_fast", "mass", "noise", "ood", "rotor", "wind"]
    assert label("gust", recipe) != IN and label("delay", recipe) == HELD_OUT
