"""ImitationConfig: groups validated on construction, the deprecated flat keywords."""

import math
import warnings
from dataclasses import fields, replace

import pytest

from gpfactors.models.imitation.config import (FLAT_NAMES, ForwardModelSettings, ImitationConfig, MAPSettings,
                                               NBPSettings, SequenceSelection, TrialSettings, motion_preset)

#: every flat keyword with a value other than its default
FLAT = dict(bootstrap_trials=3, constrained_trials=4, exploration_scale=0.5, sensor_noise=0.0, workers=2,
            max_points=50, reoptimize_every=2, gp_iterations=7, average_sensors=True, separate_dynamics_gps=True,
            planning_variance_scale=0.2, particles=30, nbp_iterations=2, nbp_action_message="backward",
            nbp_tempering=2.0, nbp_state_draws=4, nbp_selection="marginal", nbp_sequence_candidates=9,
            nbp_sequence_anchor=False, nbp_sequence_rounds=1, nbp_sequence_variance_weight=0.0, nbp_sequence_beam=5)

GROUPED = ImitationConfig(
    trials=TrialSettings(bootstrap=3, constrained=4, exploration_scale=0.5, sensor_noise=0.0, workers=2),
    forward_model=ForwardModelSettings(max_points=50, reoptimize_every=2, gp_iterations=7, average_sensors=True,
                                       separate_dynamics_gps=True),
    map=MAPSettings(variance_scale=0.2),
    nbp=NBPSettings(particles=30, iterations=2, action_message="backward", tempering=2.0, state_draws=4,
                    selection="marginal"),
    sequence=SequenceSelection(candidates=9, anchor=False, rounds=1, variance_weight=0.0, beam=5))


def test_flat_names_cover_every_group_field_once():
    targets = sorted(FLAT_NAMES.values())
    assert len(set(targets)) == len(targets) == len(FLAT) == 22
    groups = {f.name: f.type for f in fields(ImitationConfig)}
    for group, attr in targets:
        assert attr in {f.name for f in fields(getattr(ImitationConfig(), group))}
    assert {"n_components", "stride", "inference", "noise"} <= set(groups)


def test_flat_keywords_warn_and_build_the_grouped_config():
    with pytest.warns(DeprecationWarning, match="nbp_tempering -> nbp.tempering"):
        flat = ImitationConfig(**FLAT, inference="nbp", stride=2)
    assert flat == replace(GROUPED, inference="nbp", stride=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ImitationConfig.from_flat(**FLAT) == GROUPED
    # a flat keyword replaces one field of a group passed alongside
    with pytest.warns(DeprecationWarning):
        cfg = ImitationConfig(nbp=NBPSettings(particles=7), nbp_iterations=3)
    assert cfg.nbp == NBPSettings(particles=7, iterations=3)
    with pytest.warns(DeprecationWarning):
        assert replace(GROUPED, particles=11).nbp == replace(GROUPED.nbp, particles=11)


def test_flat_attributes_read_through_their_group_with_a_warning():
    for name, (group, attr) in FLAT_NAMES.items():
        with pytest.warns(DeprecationWarning, match=f"{group}.{attr}"):
            assert getattr(GROUPED, name) == FLAT[name]
    with pytest.raises(AttributeError, match="nbp_magic"):
        GROUPED.nbp_magic


def test_defaults_and_presets():
    cfg = ImitationConfig()
    assert (cfg.n_components, cfg.stride, cfg.inference) == (4, 3, "map")
    assert cfg.trials.total == 40 and cfg.validate() is cfg
    assert cfg.nbp.selection == "sequence" and cfg.sequence.variance_weight == 4.0
    assert math.isinf(motion_preset("one-leg").balance[3]) and math.isfinite(motion_preset("squat").balance[3])
    assert hash(cfg) == hash(ImitationConfig())
    with pytest.raises(TypeError):
        ImitationConfig(4, 20)        # keywords only


@pytest.mark.parametrize("build, name", [
    (lambda: ImitationConfig(inference="magic"), "inference"),
    (lambda: ImitationConfig(stride=0), "stride"),
    (lambda: ImitationConfig(n_components=2.5), "n_components"),
    (lambda: ImitationConfig(nbp={"particles": 3}), "nbp"),
    (lambda: ImitationConfig(noise=None), "noise"),
    (lambda: TrialSettings(bootstrap=0), "bootstrap"),
    (lambda: TrialSettings(constrained=-1), "constrained"),
    (lambda: TrialSettings(exploration_scale=0.0), "exploration_scale"),
    (lambda: TrialSettings(workers=-1), "workers"),
    (lambda: ForwardModelSettings(max_points=0), "max_points"),
    (lambda: ForwardModelSettings(gp_iterations=True), "gp_iterations"),
    (lambda: ForwardModelSettings(phase_input=1), "phase_input"),
    (lambda: ForwardModelSettings(local_linear_width=0.0), "local_linear_width"),
    (lambda: ForwardModelSettings(local_linear_width=math.inf), "local_linear_width"),
    (lambda: ForwardModelSettings(local_linear_ridge=-1.0), "local_linear_ridge"),
    (lambda: MAPSettings(variance_scale=0.0), "variance_scale"),
    (lambda: MAPSettings(max_iterations=0), "max_iterations"),
    (lambda: MAPSettings(expected_balance=-1.0), "expected_balance"),
    (lambda: MAPSettings(expected_balance=math.inf), "expected_balance"),
    (lambda: NBPSettings(action_message="sideways"), "action_message"),
    (lambda: NBPSettings(tempering=math.nan), "tempering"),
    (lambda: NBPSettings(selection="best"), "selection"),
    (lambda: SequenceSelection(variance_weight=-1.0), "variance_weight"),
    (lambda: SequenceSelection(beam=0), "beam"),
    (lambda: SequenceSelection(rounds=0), "rounds"),
])
def test_bad_settings_name_the_field(build, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        build()


def test_bootstrap_zero_is_fine_without_constrained_trials():
    assert TrialSettings(bootstrap=0, constrained=0).total == 0
    with pytest.raises(ValueError, match="bootstrap"):
        replace(TrialSettings(bootstrap=0, constrained=0), constrained=1)
