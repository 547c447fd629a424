"""legible: pretrained reinforcement-learning policies, served legibly.

The engine of the ``legible`` Rust project, in-process: load a set of C
pretrained Q-networks (ONNX files, or a policy set TOML), get every
policy's Q-values for a batch of states in one call, and the *legible*
action for a pursued policy (Persiani & Hellstrom, "Policy Regularization
for Legible Behavior"):

    argmax_a  Q_R(pi_R, s, a) + alpha * log P^H(pi_R | s, a)

where ``P^H(pi | s, a)`` is what an observer infers about the policy from
the action.

>>> import numpy as np, legible
>>> policies = legible.PolicySet.load("models/cartpole-targets/set.toml")
>>> out = policies.act(np.zeros(4, dtype=np.float32), "left")
>>> out.actions, out.posterior            # doctest: +SKIP

Classes: :class:`PolicySet`, :class:`ActResult`, :class:`Episode` (the
sequential observer), :class:`Agent` (SB3's ``predict``), :class:`Model`
(plain ONNX inference). Errors are :class:`LegibleError` subclasses that are
also ``FileNotFoundError`` / ``ValueError`` / ``TypeError``.
"""

from ._errors import (
    LegibleError,
    LegibleFileNotFoundError,
    LegibleOSError,
    LegibleTypeError,
    LegibleValueError,
)
from ._legible import (
    ActResult,
    Agent,
    Episode,
    Model,
    PolicySet,
    __version__,
    get_threads,
    set_threads,
)

__all__ = [
    "ActResult",
    "Agent",
    "Episode",
    "LegibleError",
    "LegibleFileNotFoundError",
    "LegibleOSError",
    "LegibleTypeError",
    "LegibleValueError",
    "Model",
    "PolicySet",
    "__version__",
    "get_threads",
    "set_threads",
]
