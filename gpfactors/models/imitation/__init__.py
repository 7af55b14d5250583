"""Dynamic imitation without a world: the latent action space, the imitation DBN as a gtsam
graph, the settings of the learning loop, its trial records, the GP forward models and the
inference of the actions (MAP / NBP, the choice of an action sequence from NBP's beliefs).

Modules: ``action_space`` (``ActionSpace``), ``dbn`` (``build_imitation_graph``,
``ImitationNoise``), ``predictors`` (``ConcatPredictor``, ``ScaledVariancePredictor``,
``FixedInputPredictor``), ``local_linear`` (``TimeVaryingLinear``, the forward model's
optional per-slice linear mean),
``config`` (``ImitationConfig`` and its groups), ``records`` (``TrialRecord``,
``TransitionData``), ``forward_models`` (``ForwardModels``), ``planning``
(``infer_actions``), ``sequence_selection`` (``select_action_sequence``),
``action_sequence`` (``rollout_viterbi``). The loop that runs the trials is
``gpfactors.control.imitation_loop``.
"""

from gpfactors.factors import ImitationDynamicsFactor
from gpfactors.models.imitation.action_space import ActionSpace
from gpfactors.models.imitation.config import (ForwardModelSettings, ImitationConfig, MAPSettings, NBPSettings,
                                               SequenceSelection, TrialSettings, motion_preset)
from gpfactors.models.imitation.dbn import (DYNAMICS_DIM, ImitationDBN, ImitationNoise, action_key,
                                            build_imitation_graph, kinematic_marginals, kinematic_posterior,
                                            state_key)
from gpfactors.models.imitation.forward_models import ForwardModels
from gpfactors.models.imitation.local_linear import TimeVaryingLinear
from gpfactors.models.imitation.planning import infer_actions
from gpfactors.models.imitation.predictors import ConcatPredictor, FixedInputPredictor, ScaledVariancePredictor
from gpfactors.models.imitation.records import TransitionData, TrialRecord
from gpfactors.models.imitation.sequence_selection import select_action_sequence

__all__ = ["DYNAMICS_DIM", "ActionSpace", "ConcatPredictor", "FixedInputPredictor", "ForwardModelSettings", "ForwardModels", "ImitationConfig",
           "ImitationDBN", "ImitationDynamicsFactor", "ImitationNoise", "MAPSettings", "NBPSettings",
           "ScaledVariancePredictor", "SequenceSelection", "TimeVaryingLinear", "TransitionData", "TrialRecord", "TrialSettings",
           "action_key", "build_imitation_graph", "infer_actions", "kinematic_marginals", "kinematic_posterior",
           "motion_preset", "select_action_sequence", "state_key"]
