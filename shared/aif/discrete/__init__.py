"""Discrete active inference: state inference, expected free energy, policies, learning.

Models as in SPM and pymdp: A[m] (n_o, n_s(f) for f in A_factor_list[m]) per modality, B[f]
(n_s, n_s, n_u) per factor, C[m] log preferences, D[f] priors, E a prior over policies.
Large models give a :class:`Likelihood` object instead of dense A (see ``likelihood``).
"""

from .box import BoxLikelihood
from .inference import Posterior, as_likelihood, free_energy, infer_states
from .learning import update_A, update_B
from .likelihood import DenseLikelihood, Evidence, Likelihood, Prediction
from .maths import (
    dirichlet_log_mean,
    dirichlet_mean,
    log_softmax,
    log_stable,
    normalise_C,
    novelty_weights,
    softmax,
)
from .planning import (
    Policies,
    action_marginals,
    construct_policies,
    expected_free_energy,
    policy_posterior,
    rollout,
    select_action,
)

__all__ = [
    "BoxLikelihood",
    "DenseLikelihood",
    "Evidence",
    "Likelihood",
    "Policies",
    "Posterior",
    "Prediction",
    "action_marginals",
    "as_likelihood",
    "construct_policies",
    "dirichlet_log_mean",
    "dirichlet_mean",
    "expected_free_energy",
    "free_energy",
    "infer_states",
    "log_softmax",
    "log_stable",
    "normalise_C",
    "novelty_weights",
    "policy_posterior",
    "rollout",
    "select_action",
    "softmax",
    "update_A",
    "update_B",
]
