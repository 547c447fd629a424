"""What :mod:`legible.ray`'s deployment runs, without Ray: ``legible
serve``'s wire protocols (``/v1/act`` JSON and the KServe v2 JSON infer),
one engine call for many requests, and the table of server-side episodes.

Everything here mirrors ``crates/serve/src`` (``act.rs``, ``kserve.rs``,
``state.rs``, ``episodes.rs``, ``worker.rs``), so that a client moves between
``legible serve`` and a Ray Serve deployment by changing the URL: the same
fields, the same checks and status codes, the same numbers (float32 values
are written as their shortest decimal form, as serde_json writes them, so
the parsed answers are equal), and the same client-carried
``episode_state``, which either server continues.

Pure Python over the extension module; Ray is not imported here.
"""

from __future__ import annotations

import json
import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from decimal import Decimal
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from ._errors import LegibleValueError
from ._legible import PolicySet, __version__

#: The largest ``alpha`` a request may ask for (``legible serve``'s).
MAX_REQUEST_ALPHA = 1e6
#: The longest episode id kept, in UTF-8 bytes.
MAX_EPISODE_ID_BYTES = 256
#: How far a belief's probabilities may sum from 1.
PRIOR_TOLERANCE = 1e-4

ACT_FIELDS = ("model", "state", "states", "policy", "alpha", "episode", "episode_state", "previous_action")
EPISODE_STATE_FIELDS = ("step", "belief", "pending")
KSERVE_INPUTS = ("state", "policy", "alpha", "episode")
KSERVE_OUTPUTS = (
    "q_values",
    "action",
    "greedy_action",
    "posterior",
    "legibility",
    "greedy_actions",
    "posteriors",
)
PURSUED_OUTPUTS = ("q_values", "action", "greedy_action", "posterior", "legibility")
STATE_ONLY_OUTPUTS = ("q_values", "greedy_actions", "posteriors")

Json = Any


class ApiError(Exception):
    """A failed request: the HTTP status and the message naming the problem
    (answered as ``{"error": message}``, as ``legible serve`` does)."""

    def __init__(self, status: int, message: str, retry_after: Optional[int] = None):
        super().__init__(message)
        self.status = status
        self.message = message
        self.retry_after = retry_after

    def body(self) -> bytes:
        return dumps({"error": self.message})

    def __reduce__(self):  # picklable across Ray processes
        return (ApiError, (self.status, self.message, self.retry_after))


def bad_request(message: str) -> ApiError:
    return ApiError(400, message)


# ---------------------------------------------------------------- JSON --


class F32List(list):
    """float32 values that :func:`dumps` writes in their shortest decimal
    form (serde_json's ``f32``), not as the float64 they widen to."""


def f32_list(a: Any) -> F32List:
    """``a``'s values as float32, each its shortest round-tripping decimal."""
    return F32List(float(str(x)) for x in np.asarray(a, dtype=np.float32).ravel())


def dumps(value: Json) -> bytes:
    """Compact JSON (as serde_json writes it); NaN and infinities refused."""
    return json.dumps(value, separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode()


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def _pairs(pairs: List[Tuple[str, Any]]) -> Dict[str, Any]:
    d: Dict[str, Any] = {}
    for k, v in pairs:
        if k in d:
            raise ValueError(f"duplicate field `{k}`")
        d[k] = v
    return d


def loads(body: Union[bytes, bytearray, str]) -> Json:
    """Strict JSON: no NaN / Infinity tokens, no duplicate keys; a 400 else."""
    try:
        return json.loads(body, parse_constant=_no_constant, object_pairs_hook=_pairs)
    except (ValueError, UnicodeDecodeError) as e:
        raise bad_request(f"malformed request body: {e}") from None


def rust_exp(x: float) -> str:
    """``x`` as Rust's ``{:e}`` writes it (``1e6``, ``2.5e-3``)."""
    d = Decimal(repr(float(x))).normalize()
    sign, digits, exp = d.as_tuple()
    assert isinstance(exp, int)
    mant = str(digits[0]) + ("." + "".join(map(str, digits[1:])) if len(digits) > 1 else "")
    return ("-" if sign else "") + f"{mant}e{exp + len(digits) - 1}"


def rust_display(x: float) -> str:
    """``x`` as Rust's ``{}`` writes an f64 (``-1``, ``0.5``, ``NaN``)."""
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if float(x).is_integer():
        return str(int(x))
    return format(Decimal(repr(float(x))), "f")


def kind(v: Json) -> str:
    """What a JSON value is, for error messages (``state.rs``'s ``kind``)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"the boolean {'true' if v else 'false'}"
    if isinstance(v, (int, float)):
        return f"the number {v!r}"
    if isinstance(v, str):
        return f'the string "{v}"' if len(v.encode()) <= 40 else "a string"
    if isinstance(v, list):
        return f"an array of {len(v)}"
    return "an object"


def _serde_type(v: Json) -> str:
    """serde's name of a value's type, for "invalid type" messages."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"boolean `{'true' if v else 'false'}`"
    if isinstance(v, int):
        return f"integer `{v}`"
    if isinstance(v, float):
        return f"floating point `{v!r}`"
    if isinstance(v, str):
        return f'string "{v}"'
    if isinstance(v, list):
        return "sequence"
    return "map"


def _is_number(v: Json) -> bool:
    return type(v) is int or type(v) is float


def shape_text(dims: Sequence[int]) -> str:
    if not dims:
        return "a scalar"
    return "[" + ", ".join(str(d) for d in dims) + "]"


# ---------------------------------------------------------------- model --


@dataclass(frozen=True)
class ModelInfo:
    """What the protocols need to know about the set (``infer.rs``'s)."""

    name: str
    version: str
    policies: Tuple[str, ...]
    n_actions: int
    dtype: str
    dims: Tuple[int, ...]
    alpha: float
    observer: Dict[str, Any]
    forgetting: float
    log_prior: Tuple[float, ...]
    form: str
    max_batch: int

    @staticmethod
    def of(policies: PolicySet, name: Optional[str] = None, max_batch: int = 64) -> "ModelInfo":
        return ModelInfo(
            name=name or policies.name,
            version="1",
            policies=tuple(policies.names),
            n_actions=policies.num_actions,
            dtype=policies.state_dtype,
            dims=tuple(policies.state_shape),
            alpha=policies.alpha,
            observer=dict(policies.observer),
            forgetting=policies.forgetting,
            log_prior=tuple(float(x) for x in policies.log_prior),
            form=policies.form,
            max_batch=max_batch,
        )

    @property
    def n_policies(self) -> int:
        return len(self.policies)

    def policy(self, name: str, what: str) -> int:
        try:
            return self.policies.index(name)
        except ValueError:
            raise bad_request(
                f"{what}: no policy '{name}' in set '{self.name}' (policies: {', '.join(self.policies)})"
            ) from None

    def check_alpha(self, alpha: Optional[float]) -> float:
        if alpha is None:
            return self.alpha
        if alpha > MAX_REQUEST_ALPHA:
            raise bad_request(
                f"alpha: {rust_exp(alpha)} is past the largest a request may ask for, "
                f"{rust_exp(MAX_REQUEST_ALPHA)} (beyond it the Q-values no longer count)"
            )
        if not (math.isfinite(alpha) and alpha >= 0.0):
            raise bad_request(
                "alpha: invalid argument 'alpha': the regularisation strength must be finite "
                f"and >= 0, got {rust_display(alpha)}"
            )
        return float(alpha)

    def metadata(self) -> Dict[str, Any]:
        """``GET /v2/models/{name}``, as ``legible serve`` answers it."""
        c, a = self.n_policies, self.n_actions
        state_dt = "INT64" if self.dtype == "int64" else "FP32"
        return {
            "inputs": [
                {"datatype": state_dt, "name": "state", "shape": [-1, *self.dims]},
                {"datatype": "BYTES", "name": "policy", "shape": [-1]},
                {"datatype": "FP64", "name": "alpha", "shape": [1]},
                {"datatype": "BYTES", "name": "episode", "shape": [-1]},
            ],
            "name": self.name,
            "outputs": [
                {"datatype": "FP32", "name": "q_values", "shape": [-1, c, a]},
                {"datatype": "INT64", "name": "action", "shape": [-1]},
                {"datatype": "INT64", "name": "greedy_action", "shape": [-1]},
                {"datatype": "FP32", "name": "posterior", "shape": [-1, c]},
                {"datatype": "FP32", "name": "legibility", "shape": [-1]},
                {"datatype": "INT64", "name": "greedy_actions", "shape": [-1, c]},
                {"datatype": "FP32", "name": "posteriors", "shape": [-1, a, c]},
            ],
            "parameters": {
                "alpha": self.alpha,
                "form": self.form,
                "max_batch": self.max_batch,
                "n_actions": a,
                "observer": self.observer,
                "policies": list(self.policies),
            },
            "platform": "legible",
            "versions": [self.version],
        }


# --------------------------------------------------------------- states --


class StateBuilder:
    """Rows of states from JSON, converted to the set's dtype, every error
    naming the element (``state.rs``)."""

    def __init__(self, dtype: str):
        self.ints = dtype == "int64"
        self.values: List[Union[int, float]] = []
        self.where: List[str] = []  # float rows: the name of each value, filled lazily on error

    def push_nested(self, v: Json, dims: Sequence[int], what: str) -> None:
        if not dims:
            self.push_value(v, what)
            return
        n, rest = dims[0], dims[1:]
        if not isinstance(v, list):
            raise bad_request(f"{what}: expected an array of {n} (the state is {shape_text(dims)}), got {kind(v)}")
        if len(v) != n:
            raise bad_request(f"{what}: expected {n} elements (the state is {shape_text(dims)}), got {len(v)}")
        if not rest and all(_is_number(x) for x in v):
            # The innermost axis of plain numbers: no per-element walk.
            if self.ints:
                for i, x in enumerate(v):
                    self.values.append(self._int(x, f"{what}[{i}]"))
            else:
                self.values.extend(v)
            return
        for i, x in enumerate(v):
            self.push_nested(x, rest, f"{what}[{i}]")

    def push_value(self, v: Json, what: str) -> None:
        if not _is_number(v):
            raise bad_request(f"{what}: expected a number, got {kind(v)}")
        self.values.append(self._int(v, what) if self.ints else v)

    def _int(self, x: Union[int, float], what: str) -> int:
        if type(x) is int and -(2**63) <= x < 2**63:
            return x
        if type(x) is float and x.is_integer() and abs(x) < 9.0e15:
            return int(x)
        raise bad_request(f"{what}: the set takes integer states, got {x!r}")

    def push_tensor(self, leaves: Sequence[Json], datatype: str, what: str) -> None:
        if datatype in ("FP32", "FP64"):
            floats = True
        elif datatype in ("INT32", "INT64"):
            floats = False
        else:
            raise bad_request(
                f"{what}: datatype {datatype} is not accepted for states (FP32, FP64, INT32 or INT64)"
            )
        for i, v in enumerate(leaves):
            at = f"{what}.data[{i}]"
            if not _is_number(v):
                raise bad_request(f"{at}: expected a number, got {kind(v)}")
            if not floats:
                if type(v) is not int or not (-(2**63) <= v < 2**63):
                    raise bad_request(f"{at}: datatype {datatype} but the value is {v!r}")
                if datatype == "INT32" and not (-(2**31) <= v < 2**31):
                    raise bad_request(f"{at}: {v} is out of range for INT32")
                self.values.append(v)
            elif self.ints:
                if float(v).is_integer() and abs(v) < 9.0e15:
                    self.values.append(int(v))
                else:
                    raise bad_request(f"{at}: the set takes integer states, got {v!r}")
            else:
                self.values.append(v)

    def finish(self, rows: int, dims: Sequence[int], name: Any) -> np.ndarray:
        """The rows as one array ``[rows, *dims]``; ``name(i)`` names value
        ``i`` for a float that is not a finite float32."""
        if self.ints:
            return np.asarray(self.values, dtype=np.int64).reshape(rows, *dims)
        try:
            wide = np.asarray(self.values, dtype=np.float64)
        except OverflowError:
            wide = np.asarray([_float_or_inf(x) for x in self.values], dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            out = wide.astype(np.float32)
        bad = np.flatnonzero(~np.isfinite(out))
        if bad.size:
            i = int(bad[0])
            raise bad_request(f"{name(i)}: {rust_display(float(wide[i]))} is not a finite float32 value")
        return out.reshape(rows, *dims)


def _float_or_inf(x: Union[int, float]) -> float:
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


def _nested_name(prefix: str, dims: Sequence[int], i: int) -> str:
    idx = []
    for d in reversed(dims):
        idx.append(i % d if d else 0)
        i //= d if d else 1
    return prefix + "".join(f"[{k}]" for k in reversed(idx))


def leaves(v: Json) -> List[Json]:
    """Every leaf of a (possibly nested) JSON array, row-major."""
    out: List[Json] = []

    def walk(x: Json) -> None:
        if isinstance(x, list):
            for y in x:
                walk(y)
        else:
            out.append(x)

    walk(v)
    return out


# -------------------------------------------------------------- engine --


@dataclass
class Job:
    """One request's rows for the engine: states ``[rows, *state]`` in the
    set's dtype, the pursued policy per row, one ``alpha`` (``None``: the
    set's), and the observer's prior per row as log-probabilities
    (``None``: the set's prior)."""

    states: np.ndarray
    pursued: np.ndarray
    alpha: Optional[float] = None
    log_prior: Optional[np.ndarray] = None

    @property
    def rows(self) -> int:
        return int(self.states.shape[0])


@dataclass
class Output:
    """What the engine computed for one job, row-major (``JobOutput``)."""

    q: np.ndarray  # float32 [rows, C, A]
    action: np.ndarray  # int64 [rows]
    greedy: np.ndarray  # int64 [rows]
    posterior: np.ndarray  # float32 [rows, C], for the returned action
    legibility: np.ndarray  # float32 [rows]
    posteriors: np.ndarray  # float32 [rows, C, A], every action's
    q_legible: np.ndarray  # float32 [rows, A]


def _engine_error(e: BaseException) -> ApiError:
    if isinstance(e, ApiError):
        return e
    if isinstance(e, (ValueError, TypeError)):
        return bad_request(str(e))
    return ApiError(500, f"the engine failed: {e}")


def compute(policies: PolicySet, jobs: Sequence[Job]) -> List[Union[Output, ApiError]]:
    """One result per job: the whole batch in one engine call per distinct
    ``alpha`` (one in the common case), or job by job if that fails, so one
    bad request fails alone (``worker.rs``'s ``compute``)."""
    try:
        return list(_compute(policies, jobs))
    except Exception as e:  # noqa: BLE001 - every failure becomes an answer
        if len(jobs) == 1:
            return [_engine_error(e)]
    out: List[Union[Output, ApiError]] = []
    for j in jobs:
        try:
            out.append(_compute(policies, [j])[0])
        except Exception as e:  # noqa: BLE001
            out.append(_engine_error(e))
    return out


def _compute(policies: PolicySet, jobs: Sequence[Job]) -> List[Output]:
    if len(jobs) == 1:
        states, pursued = jobs[0].states, jobs[0].pursued
    else:
        states = np.concatenate([j.states for j in jobs])
        pursued = np.concatenate([j.pursued for j in jobs])
    n = int(states.shape[0])
    prior = np.asarray(policies.log_prior, dtype=np.float64)
    if all(j.log_prior is None for j in jobs):
        priors = np.broadcast_to(prior, (n, prior.shape[0]))
    else:
        priors = np.concatenate(
            [j.log_prior if j.log_prior is not None else np.broadcast_to(prior, (j.rows, prior.shape[0])) for j in jobs]
        )
    priors = np.ascontiguousarray(priors, dtype=np.float64)
    alphas = [policies.alpha if j.alpha is None else float(j.alpha) for j in jobs]
    c, a = policies.num_policies, policies.num_actions
    q = np.empty((n, c, a), np.float32)
    action = np.empty(n, np.int64)
    greedy = np.empty(n, np.int64)
    posterior = np.empty((n, c), np.float32)
    legibility = np.empty(n, np.float32)
    posteriors = np.empty((n, c, a), np.float32)
    q_leg = np.empty((n, a), np.float32)
    starts = np.cumsum([0] + [j.rows for j in jobs])
    for alpha in dict.fromkeys(alphas):
        if len(set(alphas)) == 1:
            rows: Union[slice, np.ndarray] = slice(None)
            s, p, pr = states, pursued, priors
        else:
            rows = np.concatenate(
                [np.arange(starts[k], starts[k + 1]) for k, al in enumerate(alphas) if al == alpha]
            )
            s, p, pr = states[rows], pursued[rows], priors[rows]
        r = policies.act(s, p, alpha=alpha, log_prior=pr)
        q[rows] = np.transpose(r.q_values, (1, 0, 2))
        action[rows] = r.actions
        greedy[rows] = r.greedy_actions
        posterior[rows] = r.posterior
        legibility[rows] = r.legibility
        posteriors[rows] = r.posteriors
        q_leg[rows] = r.q_legible
    return [
        Output(
            q=q[s0:s1],
            action=action[s0:s1],
            greedy=greedy[s0:s1],
            posterior=posterior[s0:s1],
            legibility=legibility[s0:s1],
            posteriors=posteriors[s0:s1],
            q_legible=q_leg[s0:s1],
        )
        for s0, s1 in zip(starts[:-1], starts[1:])
    ]


# ------------------------------------------------------------ episodes --

EpisodeState = Dict[str, Any]
"""One episode's observer state, plain JSON data (``episodes.rs``):
``{"step": n, "belief": {"log_p": [...]}, "pending": {"q": [...], "action": a} | None}``;
``log_p`` holds floats with ``-inf`` for a zero (``null`` on the wire)."""


def new_state(log_prior: Sequence[float]) -> EpisodeState:
    return {"step": 0, "belief": {"log_p": [float(x) for x in log_prior]}, "pending": None}


def state_to_json(st: EpisodeState) -> Json:
    p = st["pending"]
    return {
        "step": st["step"],
        "belief": {"log_p": [None if x == -math.inf else x for x in st["belief"]["log_p"]]},
        "pending": None if p is None else {"q": F32List(p["q"]), "action": p["action"]},
    }


def _fields(obj: Dict[str, Any], allowed: Sequence[str], what: str) -> None:
    for k in obj:
        if k not in allowed:
            expected = ", ".join(f"`{a}`" for a in allowed)
            raise bad_request(f"{what}: unknown field `{k}`, expected one of {expected}")


def _u64(v: Json, what: str, bits: int = 64) -> int:
    if type(v) is not int or v < 0 or v >= 2**bits:
        raise bad_request(f"{what}: invalid type: {_serde_type(v)}, expected u{bits}")
    return v


def state_from_json(v: Json, what: str) -> EpisodeState:
    """A client-carried ``episode_state`` as a previous answer gave it."""
    if not isinstance(v, dict):
        raise bad_request(f"{what}: invalid type: {_serde_type(v)}, expected struct EpisodeState")
    _fields(v, EPISODE_STATE_FIELDS, what)
    for k in ("step", "belief"):
        if k not in v:
            raise bad_request(f"{what}: missing field `{k}`")
    step = _u64(v["step"], what)
    b = v["belief"]
    if not isinstance(b, dict):
        raise bad_request(f"{what}: invalid type: {_serde_type(b)}, expected struct Belief")
    _fields(b, ("log_p",), what)
    if "log_p" not in b:
        raise bad_request(f"{what}: missing field `log_p`")
    lp = b["log_p"]
    if not isinstance(lp, list) or not all(x is None or _is_number(x) for x in lp):
        raise bad_request(f"{what}: belief.log_p must be an array of numbers (null for a zero)")
    log_p = [-math.inf if x is None else _float_or_inf(x) for x in lp]
    p = v.get("pending")
    pending = None
    if p is not None:
        if not isinstance(p, dict):
            raise bad_request(f"{what}: invalid type: {_serde_type(p)}, expected struct Pending")
        _fields(p, ("q", "action"), what)
        for k in ("q", "action"):
            if k not in p:
                raise bad_request(f"{what}: missing field `{k}`")
        q = p["q"]
        if not isinstance(q, list) or not all(_is_number(x) for x in q):
            raise bad_request(f"{what}: pending.q must be an array of numbers")
        with np.errstate(over="ignore"):
            q32 = np.asarray([_float_or_inf(x) for x in q], dtype=np.float64).astype(np.float32)
        pending = {"q": f32_list(q32), "action": _u64(p["action"], what, 32)}
    return {"step": step, "belief": {"log_p": log_p}, "pending": pending}


def belief_problem(log_p: Sequence[float], c: int) -> Optional[str]:
    """What is wrong with a belief over ``c`` policies (``Belief::problem``)."""
    if len(log_p) != c:
        return f"has {len(log_p)} policies, the Q-values have {c}"
    for x in log_p:
        if math.isnan(x) or x == math.inf:
            return f"log-probabilities must be finite or -inf, got {rust_display(x)}"
    total = 0.0
    for x in log_p:
        total += math.exp(x)
    if abs(total - 1.0) > PRIOR_TOLERANCE:
        return f"probabilities sum to {total!r}, not 1"
    return None


def check_state(st: EpisodeState, c: int, a: int) -> None:
    """A client-carried state fits the set (``EpisodeState::check``)."""
    why = belief_problem(st["belief"]["log_p"], c)
    if why is not None:
        raise LegibleValueError(f"invalid argument 'episode_state': belief: {why}")
    p = st["pending"]
    if p is not None and len(p["q"]) != c * a:
        raise LegibleValueError(
            f"invalid argument 'episode_state': pending.q has {len(p['q'])} values, "
            f"the set has {c} policies x {a} actions"
        )


def advance(
    policies: PolicySet,
    states: Sequence[Optional[EpisodeState]],
    taken: Sequence[Optional[int]],
) -> List[Optional[EpisodeState]]:
    """Each row's state (``None``: the row is in no episode) checked against
    the set and with its pending observation folded into the belief, with
    the action the client executed (``taken``) or else the one returned
    (``EpisodeState::check`` and ``::advance``), in one engine call. Raises
    ``LegibleValueError("row i: ...")`` naming the first bad row; the inputs
    are not changed."""
    c, a = policies.num_policies, policies.num_actions
    rows: List[int] = []
    for i, st in enumerate(states):
        if st is None:
            continue
        try:
            check_state(st, c, a)
            p = st["pending"]
            if p is None:
                continue
            given = taken[i]
            act: int = given if given is not None else p["action"]
            if act >= a:
                what = "previous_action" if taken[i] is not None else "episode_state"
                raise LegibleValueError(f"invalid argument '{what}': action {act} out of range for {a} actions")
            bad = [x for x in p["q"] if not math.isfinite(x)]
            if bad:
                raise LegibleValueError(
                    f"invalid argument 'episode_state': invalid argument 'q_h': Q-values must be "
                    f"finite, got {rust_display(bad[0])}"
                )
            rows.append(i)
        except LegibleValueError as e:
            raise LegibleValueError(f"row {i}: {e}") from None
    out = list(states)
    if not rows:
        return out
    picked = [states[i] for i in rows]
    log_b = np.array([st["belief"]["log_p"] for st in picked], dtype=np.float64)  # type: ignore[index]
    q = np.array([st["pending"]["q"] for st in picked], dtype=np.float32).reshape(len(rows), c, a)  # type: ignore[index]
    acts = np.array(
        [taken[i] if taken[i] is not None else states[i]["pending"]["action"] for i in rows],  # type: ignore[index]
        dtype=np.int64,
    )
    new = policies.observe(log_b, np.ascontiguousarray(q.transpose(1, 0, 2)), acts)
    for k, i in enumerate(rows):
        out[i] = {"step": states[i]["step"], "belief": {"log_p": new[k].tolist()}, "pending": None}  # type: ignore[index]
    return out


def record(st: EpisodeState, q_row: np.ndarray, action: int) -> EpisodeState:
    """This step's observation pending (Q-values ``[C, A]``), one more step."""
    return {
        "step": st["step"] + 1,
        "belief": st["belief"],
        "pending": {"q": f32_list(q_row), "action": int(action)},
    }


class Busy(Exception):
    """An episode is checked out by another request."""


@dataclass
class _Entry:
    state: EpisodeState
    last_used: float
    busy_since: Optional[float] = None


class EpisodeTable:
    """Server-side episodes by id (``episodes.rs``'s ``EpisodeStore``): at
    most ``max_episodes``, each forgotten ``ttl_s`` after its last use, the
    least recently used one evicted when a new one needs room. A checked-out
    episode is busy until finished or released; a checkout older than
    ``lease_s`` (its request's replica died) lapses, so the episode goes on
    from its last finished step."""

    def __init__(self, max_episodes: int = 100_000, ttl_s: float = 900.0, lease_s: float = 30.0):
        self.max = max(1, int(max_episodes))
        self.ttl = float(ttl_s)
        self.lease = float(lease_s)
        self.map: "OrderedDict[str, _Entry]" = OrderedDict()
        self.counters = {"created": 0, "expired": 0, "evicted": 0, "lapsed": 0}

    def __len__(self) -> int:
        return len(self.map)

    def _busy(self, e: _Entry, now: float) -> bool:
        if e.busy_since is None:
            return False
        if now - e.busy_since > self.lease:
            e.busy_since = None
            self.counters["lapsed"] += 1
            return False
        return True

    def _sweep(self, now: float) -> None:
        while self.map:
            key, e = next(iter(self.map.items()))
            if self._busy(e, now) or now - e.last_used <= self.ttl:
                break
            del self.map[key]
            self.counters["expired"] += 1

    def _insert(self, key: str, state: EpisodeState, now: float, busy: bool) -> None:
        while len(self.map) >= self.max:
            self.map.popitem(last=False)
            self.counters["evicted"] += 1
        self.map[key] = _Entry(state, now, now if busy else None)

    def checkout(self, ids: Sequence[str], log_prior: Sequence[float]) -> List[EpisodeState]:
        """Each id's state, checked out (unknown or expired: new, from the
        prior). All or nothing: raises :class:`Busy` naming the first id
        another request holds, releasing the ones this call took."""
        now = time.monotonic()
        self._sweep(now)
        taken: List[str] = []
        out: List[EpisodeState] = []
        for key in ids:
            e = self.map.get(key)
            if e is None:
                st = new_state(log_prior)
                self._insert(key, st, now, busy=True)
                self.counters["created"] += 1
            else:
                if self._busy(e, now):
                    for k in taken:
                        self.release([k])
                    raise Busy(key)
                if now - e.last_used > self.ttl:
                    self.counters["expired"] += 1
                    e.state = new_state(log_prior)
                self.map.move_to_end(key)
                e.last_used = now
                e.busy_since = now
                st = e.state
            taken.append(key)
            out.append(st)
        return out

    def finish(self, items: Sequence[Tuple[str, EpisodeState]]) -> None:
        """Stores each episode's new state and releases it."""
        now = time.monotonic()
        for key, st in items:
            e = self.map.get(key)
            if e is None:  # evicted while its request ran: put it back
                self._insert(key, st, now, busy=False)
            else:
                e.state, e.busy_since, e.last_used = st, None, now
                self.map.move_to_end(key)

    def release(self, ids: Iterable[str]) -> None:
        """Releases episodes unchanged (their request failed)."""
        for key in ids:
            e = self.map.get(key)
            if e is not None:
                e.busy_since = None

    def get(self, key: str) -> Optional[EpisodeState]:
        e = self.map.get(key)
        return None if e is None else e.state

    def stats(self) -> Dict[str, int]:
        return {"episodes": len(self.map), **self.counters}


# ------------------------------------------------------------- /v1/act --

Episode = Optional[Tuple[str, Any]]
"""How a row takes part in an episode: ``None``, ``("server", id)`` or
``("client", state or None)`` (``None``: the first step)."""


@dataclass
class ActRequest:
    """A parsed ``/v1/act`` request."""

    single: bool
    job: Job
    names: List[str]
    episodes: List[Episode]
    previous_actions: List[Optional[int]]
    model: Optional[str] = None

    @property
    def server_ids(self) -> List[str]:
        return [e[1] for e in self.episodes if e is not None and e[0] == "server"]  # type: ignore[misc]


def _episode_id(v: str, what: str) -> str:
    if not v:
        raise bad_request(f"{what}: empty episode id")
    n = len(v.encode())
    if n > MAX_EPISODE_ID_BYTES:
        raise bad_request(f"{what}: the episode id is {n} bytes; at most {MAX_EPISODE_ID_BYTES}")
    return v


def parse_act(m: ModelInfo, body: Union[bytes, Json]) -> ActRequest:
    """``/v1/act``'s body (``act.rs``'s ``parse``)."""
    req = loads(body) if isinstance(body, (bytes, bytearray, str)) else body
    if not isinstance(req, dict):
        raise bad_request(f"malformed request body: invalid type: {_serde_type(req)}, expected struct ActRequest")
    _fields(req, ACT_FIELDS, "malformed request body")
    model = req.get("model")
    if model is not None and not isinstance(model, str):
        raise bad_request(f"malformed request body: invalid type: {_serde_type(model)}, expected a string")
    alpha = req.get("alpha")
    if alpha is not None and not _is_number(alpha):
        raise bad_request(f"malformed request body: invalid type: {_serde_type(alpha)}, expected f64")
    state, states = req.get("state"), req.get("states")
    if states is not None and not isinstance(states, list):
        raise bad_request(f"malformed request body: invalid type: {_serde_type(states)}, expected a sequence")
    b = StateBuilder(m.dtype)
    if state is not None and states is None:
        b.push_nested(state, m.dims, "state")
        single, rows = True, 1
        prefixes = ["state"]
    elif state is None and states is not None:
        if not states:
            raise bad_request("states: the batch is empty")
        for i, s in enumerate(states):
            b.push_nested(s, m.dims, f"states[{i}]")
        single, rows = False, len(states)
        prefixes = [f"states[{i}]" for i in range(rows)]
    elif state is not None:
        raise bad_request("give either `state` (one) or `states` (a batch), not both")
    else:
        raise bad_request("missing `state` (one state) or `states` (a batch)")
    per = int(np.prod(m.dims)) if m.dims else 1
    arr = b.finish(rows, m.dims, lambda i: _nested_name(prefixes[i // per], m.dims, i % per))

    def per_row(name: str, v: Json, broadcast: bool) -> List[Json]:
        if v is None:
            return [None] * rows
        if isinstance(v, list) and not single:
            if len(v) != rows:
                raise bad_request(f"{name}: {len(v)} values for {rows} states")
            return list(v)
        if single or broadcast:
            return [v] * rows
        raise bad_request(f"{name}: with `states`, give an array of one per row, got {kind(v)}")

    pursued = []
    for i, p in enumerate(per_row("policy", req.get("policy"), True)):
        what = "policy" if single else f"policy[{i}]"
        if isinstance(p, str):
            pursued.append(m.policy(p, what))
        elif p is None and m.n_policies == 1:
            pursued.append(0)
        elif p is None:
            raise bad_request(f"missing `policy`: the pursued policy, one of {', '.join(m.policies)}")
        else:
            raise bad_request(f"{what}: expected a policy name, got {kind(p)}")
    a = m.check_alpha(None if alpha is None else float(alpha))
    previous: List[Optional[int]] = []
    for i, v in enumerate(per_row("previous_action", req.get("previous_action"), True)):
        if v is None:
            previous.append(None)
        elif _is_number(v):
            if type(v) is int and 0 <= v < 2**32:
                previous.append(v)
            else:
                raise bad_request(f"previous_action[{i}]: {v!r} is not an action index")
        else:
            raise bad_request(f"previous_action[{i}]: expected an action index, got {kind(v)}")
    ids = per_row("episode", req.get("episode"), False)
    carried = per_row("episode_state", req.get("episode_state"), False)
    episodes: List[Episode] = []
    for i, (eid, st) in enumerate(zip(ids, carried)):
        if eid is None and st is None:
            episodes.append(None)
        elif isinstance(eid, str) and st is None:
            episodes.append(("server", _episode_id(eid, f"episode[{i}]")))
        elif eid is None and isinstance(st, dict):
            episodes.append(("client", state_from_json(st, f"episode_state[{i}]") if st else None))
        elif eid is None:
            raise bad_request(
                f"episode_state[{i}]: expected the object a previous response gave, got {kind(st)}"
            )
        elif isinstance(eid, str):
            raise bad_request(
                f"row {i}: give `episode` (kept by the server) or `episode_state` (kept by you), not both"
            )
        else:
            raise bad_request(f"episode[{i}]: expected an episode id (a string), got {kind(eid)}")
    job = Job(states=arr, pursued=np.asarray(pursued, dtype=np.int64), alpha=a)
    return ActRequest(
        single=single,
        job=job,
        names=[m.policies[p] for p in pursued],
        episodes=episodes,
        previous_actions=previous,
        model=model,
    )


def act_row(out: Output, r: int, policy: str, episode: Optional[Tuple[str, Any]]) -> Dict[str, Any]:
    """One row of a ``/v1/act`` answer (``ActResponse``)."""
    row: Dict[str, Any] = {
        "action": int(out.action[r]),
        "greedy_action": int(out.greedy[r]),
        "posterior": f32_list(out.posterior[r]),
        "legibility": float(str(out.legibility[r])),
        "policy": policy,
    }
    if episode is not None:
        if episode[0] == "server":
            row["episode"] = episode[1]
        else:
            row["episode_state"] = state_to_json(episode[1])
    return row


# ----------------------------------------------------------- KServe v2 --


@dataclass
class InferRequest:
    """A parsed KServe v2 infer request."""

    id: Optional[str]
    job: Job
    state_only: bool
    episodes: List[Optional[str]]
    outputs: List[str]


def _flag(params: Optional[Dict[str, Any]], key: str, what: str) -> bool:
    if not params or key not in params:
        return False
    v = params[key]
    if isinstance(v, bool):
        return v
    raise bad_request(f"{what}: parameters.{key} must be true or false, got {kind(v)}")


def _check_tensor(t: Json, i: int) -> Dict[str, Any]:
    at = f"malformed request body: inputs[{i}]"
    if not isinstance(t, dict):
        raise bad_request(f"{at}: invalid type: {_serde_type(t)}, expected struct InferInput")
    for k in ("name", "shape", "datatype"):
        if k not in t:
            raise bad_request(f"{at}: missing field `{k}`")
    if not isinstance(t["name"], str) or not isinstance(t["datatype"], str):
        raise bad_request(f"{at}: name and datatype must be strings")
    shape = t["shape"]
    if not isinstance(shape, list) or not all(type(d) is int for d in shape):
        raise bad_request(f"{at}.shape: expected an array of integers")
    params = t.get("parameters")
    if params is not None and not isinstance(params, dict):
        raise bad_request(f"{at}.parameters: expected an object")
    if params and "binary_data_size" in params:
        raise bad_request(
            f"input '{t['name']}': binary tensor data is not supported by legible.ray (the JSON "
            "form only): send the values in `data`"
        )
    if t.get("data") is None:
        raise bad_request(f"input '{t['name']}': neither data nor parameters.binary_data_size")
    return t


def _kserve_per_row(t: Dict[str, Any], rows: int) -> List[Json]:
    v = leaves(t["data"])
    shape = t["shape"]
    ok = len(shape) == 1 and shape[0] in (rows, 1)
    if not ok or len(v) != shape[0]:
        raise bad_request(
            f"input '{t['name']}': shape {shape} with {len(v)} values, expected [{rows}] (or [1] for every row)"
        )
    return v if len(v) == rows else [v[0]] * rows


def parse_infer(m: ModelInfo, body: Union[bytes, Json]) -> InferRequest:
    """A KServe v2 JSON infer request (``kserve.rs``'s ``parse``)."""
    req = loads(body) if isinstance(body, (bytes, bytearray, str)) else body
    if not isinstance(req, dict):
        raise bad_request(f"malformed request body: invalid type: {_serde_type(req)}, expected struct InferRequest")
    if "inputs" not in req:
        raise bad_request("malformed request body: missing field `inputs`")
    if not isinstance(req["inputs"], list):
        raise bad_request(f"malformed request body: inputs: invalid type: {_serde_type(req['inputs'])}, expected a sequence")
    rid = req.get("id")
    if rid is not None and not isinstance(rid, str):
        raise bad_request(f"malformed request body: id: invalid type: {_serde_type(rid)}, expected a string")
    params = req.get("parameters")
    if params is not None and not isinstance(params, dict):
        raise bad_request("malformed request body: parameters: expected an object")
    inputs = [_check_tensor(t, i) for i, t in enumerate(req["inputs"])]
    seen: List[str] = []
    for t in inputs:
        if t["name"] not in KSERVE_INPUTS:
            raise bad_request(f"unknown input '{t['name']}' (inputs: {', '.join(KSERVE_INPUTS)})")
        if t["name"] in seen:
            raise bad_request(f"input '{t['name']}' is given twice")
        seen.append(t["name"])
    if params and any(k in params for k in ("sequence_id", "sequence_start", "sequence_end")):
        raise bad_request(
            "the sequence extension (parameters.sequence_id) is not supported by legible.ray: "
            "use the 'episode' input (server-side episodes) or /v1/act's episode_state"
        )
    find = {t["name"]: t for t in inputs}
    state = find.get("state")
    if state is None:
        raise bad_request("missing input 'state'")
    shape = state["shape"]
    dims_ok = len(shape) == len(m.dims) + 1 and all(s == d for s, d in zip(shape[1:], m.dims))
    if not dims_ok or shape[0] < 1:
        raise bad_request(
            f"input 'state': shape {shape}, the set takes [B, {shape_text(m.dims).strip('[]')}] (B >= 1)"
        )
    rows = shape[0]
    values = leaves(state["data"])
    want = rows * (int(np.prod(m.dims)) if m.dims else 1)
    if len(values) != want:
        raise bad_request(f"input 'state': shape {shape} holds {want} values, data has {len(values)}")
    b = StateBuilder(m.dtype)
    b.push_tensor(values, state["datatype"], "input 'state'")
    arr = b.finish(rows, m.dims, lambda i: f"input 'state'.data[{i}]")

    state_only = False
    p = find.get("policy")
    if p is None and m.n_policies == 1:
        pursued = [0] * rows
    elif p is None:
        state_only, pursued = True, [0] * rows
    else:
        pursued = []
        for i, x in enumerate(_kserve_per_row(p, rows)):
            dt = p["datatype"]
            if dt == "BYTES" and isinstance(x, str):
                pursued.append(m.policy(x, f"input 'policy'.data[{i}]"))
            elif dt in ("INT32", "INT64") and type(x) is int:
                if not 0 <= x < m.n_policies:
                    raise bad_request(f"input 'policy'.data[{i}]: {x} is not a policy index (0..{m.n_policies})")
                pursued.append(x)
            elif dt in ("BYTES", "INT32", "INT64"):
                raise bad_request(f"input 'policy'.data[{i}]: datatype {dt} but the value is {kind(x)}")
            else:
                raise bad_request(
                    f"input 'policy': datatype {dt}, expected BYTES (names) or INT32/INT64 (indices)"
                )
    alpha: Optional[float] = None
    at = find.get("alpha")
    if at is not None:
        v = leaves(at["data"])
        if at["datatype"] in ("FP32", "FP64") and len(v) == 1 and _is_number(v[0]):
            alpha = float(v[0])
        else:
            raise bad_request(
                f"input 'alpha': expected one FP32 or FP64 value, got {at['datatype']} {kind(at['data'])}"
            )
    e = find.get("episode")
    if e is None:
        episodes: List[Optional[str]] = [None] * rows
    elif state_only:
        raise bad_request("input 'episode' needs input 'policy': an episode's step chooses an action")
    else:
        episodes = []
        for i, v in enumerate(_kserve_per_row(e, rows)):
            if e["datatype"] == "BYTES" and isinstance(v, str) and v:
                episodes.append(_episode_id(v, f"input 'episode'.data[{i}]"))
            else:
                raise bad_request(
                    f"input 'episode'.data[{i}]: expected a non-empty BYTES id, got {e['datatype']} {kind(v)}"
                )
    outputs = requested_outputs(req, state_only)
    job = Job(states=arr, pursued=np.asarray(pursued, dtype=np.int64), alpha=m.check_alpha(alpha))
    return InferRequest(id=rid, job=job, state_only=state_only, episodes=episodes, outputs=outputs)


def requested_outputs(req: Dict[str, Any], state_only: bool) -> List[str]:
    all_binary = _flag(req.get("parameters"), "binary_data_output", "the request")
    if all_binary:
        raise bad_request(
            "the request: parameters.binary_data_output: binary tensor data is not supported by "
            "legible.ray (the JSON form only)"
        )
    outs = req.get("outputs")
    if outs is None:
        return list(STATE_ONLY_OUTPUTS if state_only else PURSUED_OUTPUTS)
    if not isinstance(outs, list):
        raise bad_request(f"malformed request body: outputs: invalid type: {_serde_type(outs)}, expected a sequence")
    names = []
    for i, o in enumerate(outs):
        if not isinstance(o, dict) or not isinstance(o.get("name"), str):
            raise bad_request(f"malformed request body: outputs[{i}]: missing field `name`")
        name = o["name"]
        if name not in KSERVE_OUTPUTS:
            raise bad_request(f"unknown output '{name}' (outputs: {', '.join(KSERVE_OUTPUTS)})")
        if state_only and name not in STATE_ONLY_OUTPUTS:
            raise bad_request(
                f"output '{name}' needs input 'policy' (the pursued policy); without it the "
                f"outputs are {', '.join(STATE_ONLY_OUTPUTS)}"
            )
        op = o.get("parameters")
        if isinstance(op, dict) and "classification" in op:
            raise bad_request(f"output '{name}': the classification extension is not implemented")
        if _flag(op if isinstance(op, dict) else None, "binary_data", f"output '{name}'"):
            raise bad_request(
                f"output '{name}': parameters.binary_data: binary tensor data is not supported by "
                "legible.ray (the JSON form only)"
            )
        names.append(name)
    return names


def infer_answer(m: ModelInfo, req: InferRequest, out: Output) -> Dict[str, Any]:
    """The KServe v2 JSON answer (``kserve.rs``'s ``infer``): FP32 data as
    the float64 values of the float32 results, as ``legible serve`` writes."""
    b, c, a = out.action.shape[0], m.n_policies, m.n_actions
    tensors = []
    for name in req.outputs:
        if name == "q_values":
            shape, dt, data = [b, c, a], "FP32", out.q
        elif name == "action":
            shape, dt, data = [b], "INT64", out.action
        elif name == "greedy_action":
            shape, dt, data = [b], "INT64", out.greedy
        elif name == "posterior":
            shape, dt, data = [b, c], "FP32", out.posterior
        elif name == "greedy_actions":
            shape, dt, data = [b, c], "INT64", np.argmax(out.q, axis=2)
        elif name == "posteriors":
            shape, dt, data = [b, a, c], "FP32", np.transpose(out.posteriors, (0, 2, 1))
        else:
            shape, dt, data = [b], "FP32", out.legibility
        flat = np.asarray(data).ravel()
        values = flat.astype(np.float64).tolist() if dt == "FP32" else flat.astype(np.int64).tolist()
        tensors.append({"data": values, "datatype": dt, "name": name, "shape": shape})
    answer: Dict[str, Any] = {"model_name": m.name, "model_version": m.version}
    if req.id is not None:
        answer["id"] = req.id
    answer["outputs"] = tensors
    return answer


def server_metadata(m: ModelInfo, threads: int) -> Dict[str, Any]:
    """``GET /v2``: what ``legible serve`` says, for this one model."""
    return {
        "engine": {"runtime": "ray", "threads": threads},
        "extensions": [],
        "models": [m.name],
        "name": "legible",
        "version": __version__,
    }


__all__ = [
    "ApiError",
    "ActRequest",
    "Busy",
    "EpisodeTable",
    "InferRequest",
    "Job",
    "ModelInfo",
    "Output",
    "act_row",
    "advance",
    "check_state",
    "compute",
    "dumps",
    "infer_answer",
    "loads",
    "new_state",
    "parse_act",
    "parse_infer",
    "record",
    "server_metadata",
    "state_from_json",
    "state_to_json",
]
