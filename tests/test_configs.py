"""Every config composes and validates (the lightning-hydra-template habit)."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from pimpcs.experiments.config import build_spec
from pimpcs.experiments.table_i import TABLE_I, controller_number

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
    assert len(files) == 10  # the quadrotor's suite (the default system's)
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
    assert cfg.hydra.sweeper._target_ == "pimpcs.experiments.tuning.sweeper.OptunaSweeper"
    assert "w4" in cfg.hydra.sweeper.search_space
    build_spec(cfg)


def test_the_sweeper_entry_point_and_its_former_module_name_one_class():
    """pyproject's ``hydra.plugins`` entry point, the sweeper config's ``_target_`` and the
    former module ``pimpcs.experiments.tune`` (kept for installs made before the split) all
    name :class:`pimpcs.experiments.tuning.OptunaSweeper`; Hydra looks a plugin up by its
    class's own ``module.name``, so that is what ``_target_`` says."""
    import importlib
    import tomllib

    from hydra.utils import get_class

    from pimpcs.experiments import tune, tuning

    pyproject = tomllib.loads((CONF.parent / "pyproject.toml").read_text())
    entry = pyproject["project"]["entry-points"]["hydra.plugins"]["pimpcs_optuna"]
    module, _, name = entry.partition(":")
    assert getattr(importlib.import_module(module), name) is tuning.OptunaSweeper
    target = _compose(["+sweep=tune"], return_hydra_config=True).hydra.sweeper._target_
    assert get_class(target) is tuning.OptunaSweeper
    cls = tuning.OptunaSweeper
    assert target == f"{cls.__module__}.{cls.__name__}"
    assert tune.OptunaSweeper is tuning.OptunaSweeper


def test_every_experiment_composes_and_validates():
    for f in sorted((CONF / "experiment").glob("*.yaml")):
        build_spec(_compose([f"+experiment={f.stem}"]))


def test_data_scenarios_come_from_the_scenario_group_and_bad_names_are_named():
    from pimpcs.experiments.config import ConfigError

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
