"""Type stubs of the extension module (see the docstrings for details)."""

from os import PathLike
from typing import Any, Dict, List, Literal, Mapping, Optional, Sequence, Tuple, Union, final

import numpy as np
import numpy.typing as npt

__all__ = ["PolicySet", "ActResult", "Episode", "Agent", "Model", "set_threads", "get_threads", "__version__"]

__version__: str

_Path = Union[str, "PathLike[str]"]
_Observer = Union[
    Literal["greedy", "boltzmann", "epsilon_greedy"], Mapping[str, Union[str, float]]
]
_Policy = Union[str, int]

def set_threads(n: int) -> None:
    """How many threads the engine may use for one call (default 1)."""

def get_threads() -> int:
    """How many threads the engine may use for one call."""

@final
class ActResult:
    """Legible actions and the observer's inference for B states (or one)."""

    @property
    def actions(self) -> Union[int, npt.NDArray[np.int64]]:
        """The legible actions, int64 ``[B]`` (an int for one state)."""
    @property
    def greedy_actions(self) -> Union[int, npt.NDArray[np.int64]]:
        """``argmax_a Q_R(pi_R, s, a)``, int64 ``[B]``."""
    @property
    def posterior(self) -> npt.NDArray[np.float32]:
        """``P^H(pi | s, a)`` for the action taken, ``[B, C]``."""
    @property
    def posterior_greedy(self) -> npt.NDArray[np.float32]:
        """``P^H(pi | s, a)`` for the greedy action, ``[B, C]``."""
    @property
    def legibility(self) -> Union[float, npt.NDArray[np.float32]]:
        """``P^H(pi_R | s, a)`` for the action taken, ``[B]``."""
    @property
    def q_values(self) -> npt.NDArray[np.float32]:
        """Every policy's Q-values, ``[C, B, A]``."""
    @property
    def q_legible(self) -> npt.NDArray[np.float32]:
        """``Q_R(pi_R, s, a) + alpha log P^H(pi_R | s, a)``, ``[B, A]``."""
    @property
    def posteriors(self) -> npt.NDArray[np.float32]:
        """``P^H(pi | s, a)`` for every candidate action, ``[B, C, A]``."""
    def __len__(self) -> int: ...

@final
class PolicySet:
    """C pretrained policies answering Q-values and legible actions."""

    @staticmethod
    def load(path: Union[_Path, Sequence[_Path]]) -> "PolicySet":
        """A set file (``.toml``) or one or more model files (ONNX, safetensors, torch.save, SB3 .zip)."""
    @property
    def name(self) -> str: ...
    @property
    def names(self) -> List[str]:
        """The policies' names (the C axis of every array)."""
    @property
    def num_policies(self) -> int: ...
    @property
    def num_actions(self) -> int: ...
    @property
    def state_shape(self) -> Tuple[int, ...]:
        """One state's shape, without the batch axis."""
    @property
    def state_dtype(self) -> str:
        """``"float32"`` or ``"int64"``: states must have it (never cast)."""
    @property
    def alpha(self) -> float: ...
    @property
    def observer(self) -> Dict[str, Union[str, float]]: ...
    @property
    def forgetting(self) -> float:
        """The sequential observer's forgetting factor lambda (1: none)."""
    @property
    def log_prior(self) -> npt.NDArray[np.float64]:
        """The observer's prior as natural-log probabilities, ``[C]``."""
    @property
    def form(self) -> str:
        """How the set runs its policies, as ``legible serve``'s metadata says."""
    def q_values(self, states: npt.NDArray[Any], allow_non_finite: bool = False) -> npt.NDArray[np.float32]:
        """Every policy's Q-values, ``[C, B, A]`` (``[C, A]`` for one state); NaN or infinite states raise unless allowed."""
    @property
    def outputs(self) -> List[str]:
        """Per policy, ``"q_values"`` or ``"log_probs"`` (an actor-critic policy's ``log pi`` in place of Q)."""
    def values(self, states: npt.NDArray[Any]) -> Optional[npt.NDArray[np.float32]]:
        """Every policy's value head ``V(s)``, ``[C, B]`` (``[C]`` for one state), NaN without one; ``None`` when no policy has one."""
    def act(
        self,
        states: npt.NDArray[Any],
        policy: Union[_Policy, Sequence[_Policy], npt.NDArray[Any]],
        alpha: Optional[float] = None,
        observer: Optional[_Observer] = None,
        sample: Optional[float] = None,
        seed: Optional[int] = None,
        allow_non_finite: bool = False,
        log_prior: Optional[npt.NDArray[np.float64]] = None,
    ) -> ActResult:
        """The legible actions when the agent pursues ``policy`` (one, or one per state), against the set's prior or ``log_prior`` (``[C]`` or ``[B, C]`` log-probabilities); NaN or infinite states raise unless allowed."""
    def observe(
        self,
        log_belief: npt.NDArray[np.float64],
        q_values: npt.NDArray[np.float32],
        actions: Union[int, npt.NDArray[np.int64]],
        observer: Optional[_Observer] = None,
        forgetting: Optional[float] = None,
    ) -> npt.NDArray[np.float64]:
        """The sequential observer's update of caller-held beliefs (``[C]`` or ``[B, C]`` log-probabilities) after ``actions`` in states with ``q_values`` (``[C, A]`` or ``[C, B, A]``)."""
    def episode(
        self,
        policy: _Policy,
        alpha: Optional[float] = None,
        observer: Optional[_Observer] = None,
        n: int = 1,
        forgetting: Optional[float] = None,
    ) -> "Episode":
        """A sequential observer for ``n`` episodes at once."""
    def agent(
        self,
        policy: _Policy,
        alpha: Optional[float] = None,
        observer: Optional[_Observer] = None,
        sequential: bool = False,
        sample_tau: float = 1.0,
    ) -> "Agent":
        """An SB3-style agent: ``predict(obs, deterministic=True)``."""
    def __len__(self) -> int: ...

@final
class Episode:
    """The sequential observer: one belief per episode, updated each step."""

    def step(self, states: npt.NDArray[Any]) -> ActResult:
        """Legible actions for one state per episode; beliefs updated."""
    def reset(self, index: Optional[int] = None) -> None:
        """Every episode (or episode ``index``) back to the prior."""
    @property
    def belief(self) -> npt.NDArray[np.float64]:
        """``P_t(pi)``, ``[n, C]`` (``[C]`` for one episode)."""
    @property
    def num_episodes(self) -> int: ...
    @property
    def policy(self) -> str: ...
    @property
    def alpha(self) -> float: ...

@final
class Agent:
    """A legible agent with stable-baselines3's ``predict`` call."""

    def predict(
        self,
        observation: npt.NDArray[Any],
        state: Optional[Any] = None,
        episode_start: Optional[npt.NDArray[np.bool_]] = None,
        deterministic: bool = False,
    ) -> Tuple[npt.NDArray[np.int64], None]:
        """``(actions, None)``, as SB3's ``model.predict``."""
    @property
    def policy(self) -> str: ...

@final
class Model:
    """An ONNX model compiled once and run on numpy arrays."""

    @staticmethod
    def load(path: _Path) -> "Model": ...
    @property
    def inputs(self) -> List[Dict[str, str]]: ...
    @property
    def outputs(self) -> List[Dict[str, str]]: ...
    def run(
        self, x: Union[npt.NDArray[Any], Mapping[str, npt.NDArray[Any]]]
    ) -> Union[npt.NDArray[Any], Dict[str, npt.NDArray[Any]]]:
        """One array (one output) or a dict of arrays by output name."""
