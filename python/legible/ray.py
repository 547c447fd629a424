"""legible on Ray: a Ray Serve deployment and Ray Data batch inference on
the in-process engine, with episodes that outlive any one replica.

Serve (``pip install legible[ray]``, then from the repository root)::

    serve run legible.ray:app policies=models/cartpole-targets/set.toml
    curl -d '{"state": [0.01, 0.02, 0.03, 0.04], "policy": "left"}' localhost:8000/v1/act

- :class:`LegibleDeployment` loads a policy set once per replica and calls
  the engine in-process (no Rust server beside Ray). Concurrent requests
  to a replica become one engine call (``@serve.batch``, with
  ``max_batch_size`` and ``batch_wait_timeout_s``). Its HTTP ingress
  answers ``/v1/act`` and the KServe v2 JSON routes (``/v2/health/ready``,
  ``/v2/models/{name}``, ``/v2/models/{name}/infer``) as ``legible serve``
  does, so a client moves between them by changing the URL; a
  ``DeploymentHandle`` offers :meth:`~LegibleDeployment.act`,
  :meth:`~LegibleDeployment.q_values` and
  :meth:`~LegibleDeployment.episode_step` to Python callers, with numpy
  arrays in and out.
- :func:`app` is the application builder (typed arguments,
  :class:`LegibleArgs`), for ``serve run`` and ``serve deploy``
  (``deploy/ray/serve_config.yaml``).
- Episodes: every step's answer can carry the observer's belief
  (``episode_state``, client-carried), so any replica answers any step;
  episodes kept by id live in :class:`EpisodeStore`, one named Ray actor
  the replicas share (two actor calls per request with id-keyed steps:
  checkout and finish), not in a replica's memory, so a replica that dies
  loses nothing.
- Ray Data: :class:`BatchPredictor` for ``Dataset.map_batches`` adds the
  legible action, the observer's posterior and every policy's Q-values to
  a dataset of states; :func:`legibility` is the paper's ``L`` over a
  dataset in one call.
"""

import functools
import os
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

try:
    import ray
    from pydantic import BaseModel, Field
    from ray import serve
    from starlette.requests import Request
    from starlette.responses import Response
except ImportError as _e:  # pragma: no cover - exercised without Ray installed
    raise ImportError(
        "legible.ray needs Ray Serve and Ray Data, which are not installed here "
        f"({_e}): pip install legible[ray]   (that is ray[serve,data]>=2.9 and pydantic)"
    ) from _e

import numpy as np

from . import _serve as wire
from ._errors import LegibleTypeError, LegibleValueError
from ._legible import PolicySet, get_threads, set_threads

#: The Ray namespace of the episode stores (named, detached actors).
STORE_NAMESPACE = "legible"


# ------------------------------------------------------ episode store --


@ray.remote(num_cpus=0, max_restarts=-1)
class EpisodeStore:
    """Server-side episodes (``episode`` ids) shared by every replica of a
    deployment: one named, detached Ray actor holding an
    :class:`~legible._serve.EpisodeTable` (LRU-bounded, with a time-to-live,
    as ``legible serve``'s store). A step on any replica checks its
    episodes out, computes, and stores the new states before it answers, so
    the next step, on whichever replica, goes on from it. A step whose
    replica died mid-request lapses after ``lease_s`` and the episode goes
    on from its last answered step.

    Its cost: two actor calls (checkout, finish) per request with id-keyed
    rows, however many; client-carried episodes need none.
    If the store actor itself dies, Ray restarts it empty and the episodes
    it held are lost (client-carried ones are not): ``stats()["restarted"]``
    says so."""

    def __init__(self, max_episodes: int = 100_000, ttl_s: float = 900.0, lease_s: float = 30.0):
        self._table = wire.EpisodeTable(max_episodes, ttl_s, lease_s)
        self._restarted = bool(ray.get_runtime_context().was_current_actor_reconstructed)

    def checkout(self, ids: List[str], log_prior: List[float]) -> Tuple[str, Any]:
        """``("ok", states)`` (checked out), or ``("busy", id)``."""
        try:
            return ("ok", self._table.checkout(ids, log_prior))
        except wire.Busy as b:
            return ("busy", str(b.args[0]))

    def finish(self, items: List[Tuple[str, Dict[str, Any]]]) -> None:
        self._table.finish(items)

    def release(self, ids: List[str]) -> None:
        self._table.release(ids)

    def get(self, episode: str) -> Optional[Dict[str, Any]]:
        """An episode's state (JSON form), or ``None``."""
        st = self._table.get(episode)
        return None if st is None else wire.state_to_json(st)

    def stats(self) -> Dict[str, Any]:
        return {**self._table.stats(), "restarted": self._restarted}


def episode_store(
    name: str, max_episodes: int = 100_000, ttl_s: float = 900.0, lease_s: float = 30.0
) -> "ray.actor.ActorHandle":
    """The :class:`EpisodeStore` named ``name`` (created, detached, if it
    does not exist yet). ``ray.kill(episode_store(name))`` frees it."""
    return EpisodeStore.options(  # type: ignore[attr-defined]
        name=name, namespace=STORE_NAMESPACE, lifetime="detached", get_if_exists=True
    ).remote(max_episodes, ttl_s, lease_s)


# ------------------------------------------------------------ answers --


@dataclass(frozen=True)
class ActAnswer:
    """What the handle methods answer: numpy arrays named as
    :class:`legible.ActResult`'s attributes (for one state given without a
    batch axis, the batch axis is dropped and actions are ints), plus the
    episode each row is in."""

    actions: Any  # int64 [B] (an int for one state)
    greedy_actions: Any
    posterior: np.ndarray  # float32 [B, C]
    legibility: Any  # float32 [B]
    q_values: np.ndarray  # float32 [C, B, A]
    q_legible: np.ndarray  # float32 [B, A]
    posteriors: np.ndarray  # float32 [B, C, A]
    #: Client-carried episodes: the state to send with the next step, one
    #: per row (one dict for one state); ``None`` outside an episode.
    episode_state: Any = None
    #: Server-side episodes: ``{"id": ..., "step": n}`` per row.
    episode: Any = None
    #: The replica that answered.
    replica: Optional[str] = None


def _answer(
    out: wire.Output, single: bool, replica: str, episode_state: Any = None, episode: Any = None
) -> ActAnswer:
    q = np.ascontiguousarray(np.transpose(out.q, (1, 0, 2)))
    if single:
        return ActAnswer(
            actions=int(out.action[0]),
            greedy_actions=int(out.greedy[0]),
            posterior=out.posterior[0],
            legibility=float(out.legibility[0]),
            q_values=q[:, 0, :],
            q_legible=out.q_legible[0],
            posteriors=out.posteriors[0],
            episode_state=None if episode_state is None else episode_state[0],
            episode=None if episode is None else episode[0],
            replica=replica,
        )
    return ActAnswer(
        actions=out.action,
        greedy_actions=out.greedy,
        posterior=out.posterior,
        legibility=out.legibility,
        q_values=q,
        q_legible=out.q_legible,
        posteriors=out.posteriors,
        episode_state=episode_state,
        episode=episode,
        replica=replica,
    )


def _tracked(method: Any) -> Any:
    """Counts a handle method's calls in flight (for the inline path)."""

    @functools.wraps(method)
    async def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        self._in_flight += 1
        try:
            return await method(self, *args, **kwargs)
        finally:
            self._in_flight -= 1

    return wrapper


def _json(status: int, value: Any, headers: Optional[Dict[str, str]] = None) -> Response:
    return Response(wire.dumps(value), status_code=status, media_type="application/json", headers=headers)


def _error(e: wire.ApiError) -> Response:
    headers = None if e.retry_after is None else {"retry-after": str(e.retry_after)}
    return Response(e.body(), status_code=e.status, media_type="application/json", headers=headers)


# ---------------------------------------------------------- deployment --


@serve.deployment(name="legible", ray_actor_options={"num_cpus": 1}, max_ongoing_requests=128)
class LegibleDeployment:
    """A policy set served on Ray Serve: loaded once per replica, the engine
    called in-process, concurrent requests batched into one engine call.

    Arguments (``LegibleDeployment.bind(policies=...)``, or :func:`app`):
    ``policies`` (a set file or model files, as :meth:`legible.PolicySet.load`
    takes), ``name`` (the model's name in the KServe routes; default the
    set's), ``max_batch_size`` (most requests in one engine call),
    ``batch_wait_timeout_s`` (how long a batch waits for more requests; 0:
    whatever is queued runs at once, as ``legible serve`` does),
    ``max_request_rows`` (most states in one request, ``legible serve``'s
    ``--max-batch``), ``threads`` (engine threads per call), and the
    episode store's ``max_episodes``, ``episode_ttl_s``, ``episode_lease_s``
    and ``store_name``; ``max_body_bytes`` bounds a request body (413).
    ``inline``: a lone one-row request on an idle replica (no other request
    in flight) is computed at once instead of through the batch queue, as
    ``legible serve``'s inline path does; concurrent requests are batched.
    """

    def __init__(
        self,
        policies: Union[str, Sequence[str]],
        name: Optional[str] = None,
        max_batch_size: int = 16,
        batch_wait_timeout_s: float = 0.0,
        max_request_rows: int = 64,
        threads: int = 1,
        max_episodes: int = 100_000,
        episode_ttl_s: float = 900.0,
        episode_lease_s: float = 30.0,
        store_name: Optional[str] = None,
        max_body_bytes: int = 4 * 1024 * 1024,
        inline: bool = True,
    ):
        set_threads(threads)
        self._set = PolicySet.load(policies)
        self._info = wire.ModelInfo.of(self._set, name=name, max_batch=max_request_rows)
        engine: Any = self._engine  # @serve.batch's handler, with its setters
        engine.set_max_batch_size(max_batch_size)
        engine.set_batch_wait_timeout_s(batch_wait_timeout_s)
        self._max_rows = max_request_rows
        self._max_body = max_body_bytes
        # A lone one-row request on an idle replica runs at once, with no
        # hop through the batch queue (as `legible serve`'s inline path);
        # off when batches are asked to wait for company.
        self._inline = inline and batch_wait_timeout_s == 0
        self._in_flight = 0
        self._store_args = (max_episodes, episode_ttl_s, episode_lease_s)
        ctx = serve.get_replica_context()
        rid = getattr(ctx, "replica_id", None)
        self._replica = getattr(rid, "unique_id", None) or getattr(ctx, "replica_tag", "?")
        self._actor_name = rid.to_full_id_str() if rid is not None and hasattr(rid, "to_full_id_str") else None
        self._store_name = store_name or f"legible-episodes:{ctx.app_name}:{ctx.deployment}"
        self._store: Any = None
        self._counts = {"engine_calls": 0, "requests": 0, "rows": 0, "largest_batch": 0, "inline": 0}

    # -- the engine: one call per batch of requests --

    @serve.batch(max_batch_size=16, batch_wait_timeout_s=0.0)
    async def _engine(self, jobs: List[wire.Job]) -> List[Union[wire.Output, wire.ApiError]]:
        c = self._counts
        c["engine_calls"] += 1
        c["requests"] += len(jobs)
        c["rows"] += sum(j.rows for j in jobs)
        c["largest_batch"] = max(c["largest_batch"], len(jobs))
        return wire.compute(self._set, jobs)

    async def _run(self, job: wire.Job) -> wire.Output:
        if job.rows > self._max_rows:
            raise wire.bad_request(
                f"{job.rows} states in one request, more than max_batch = {self._max_rows}: split the request"
            )
        if self._inline and self._in_flight <= 1 and job.rows == 1:
            c = self._counts
            c["engine_calls"] += 1
            c["requests"] += 1
            c["rows"] += 1
            c["inline"] += 1
            out = wire.compute(self._set, [job])[0]
        else:
            out = await self._engine(job)
        if isinstance(out, wire.ApiError):
            raise out
        return out

    def _episodes(self) -> Any:
        if self._store is None:
            self._store = episode_store(self._store_name, *self._store_args)
        return self._store

    async def _store_call(self, ref: Any) -> Any:
        """An EpisodeStore call's result; a 503 naming the store if it is
        down (Ray restarts it, empty)."""
        try:
            return await ref
        except ray.exceptions.RayActorError as e:
            raise wire.ApiError(
                503,
                f"the episode store (actor '{self._store_name}') is unavailable ({type(e).__name__}); "
                "episodes kept by id may be lost: retry, or carry the belief with `episode_state`",
                retry_after=1,
            ) from None

    async def _step(
        self,
        job: wire.Job,
        episodes: Sequence[wire.Episode],
        previous: Sequence[Optional[int]],
    ) -> Tuple[wire.Output, List[Optional[Tuple[str, Any]]]]:
        """Runs a job whose rows may be episode steps: server-side ones
        checked out of the store (409 if another request holds one),
        pending observations folded in, the engine run with each row's
        belief as its prior, the new states recorded (stored, or handed
        back). What each row's answer says about its episode, beside."""
        m = self._info
        states: List[Optional[wire.EpisodeState]] = [None] * job.rows
        ids: List[str] = [str(e[1]) for e in episodes if e is not None and e[0] == "server"]
        held: List[str] = []
        try:
            if ids:
                store = self._episodes()
                status, got = await self._store_call(store.checkout.remote(ids, list(m.log_prior)))
                if status == "busy":
                    raise wire.ApiError(
                        409,
                        f"episode '{got}' is in use by another request: send an episode's steps one at a time",
                    )
                held = list(ids)
                server_states = iter(got)
            for i, e in enumerate(episodes):
                if e is None:
                    continue
                if e[0] == "server":
                    states[i] = next(server_states)
                else:
                    states[i] = e[1] if e[1] is not None else wire.new_state(m.log_prior)
            if any(s is not None for s in states):
                try:
                    states = wire.advance(self._set, states, previous)
                except (LegibleValueError, ValueError) as err:
                    raise wire.bad_request(str(err)) from None
                prior = np.asarray(m.log_prior, dtype=np.float64)
                job.log_prior = np.array(
                    [s["belief"]["log_p"] if s is not None else prior for s in states], dtype=np.float64
                )
            out = await self._run(job)
            refs: List[Optional[Tuple[str, Any]]] = [None] * job.rows
            finished = []
            for i, (e, st) in enumerate(zip(episodes, states)):
                if e is None or st is None:
                    continue
                new = wire.record(st, out.q[i], int(out.action[i]))
                if e[0] == "server":
                    finished.append((e[1], new))
                    refs[i] = ("server", {"id": e[1], "step": new["step"]})
                else:
                    refs[i] = ("client", new)
            if finished:
                await self._store_call(self._episodes().finish.remote(finished))
                held = []
            return out, refs
        finally:
            if held:
                self._episodes().release.remote(held)

    # -- HTTP --

    async def __call__(self, request: Request) -> Response:
        path = request.url.path
        root = request.scope.get("root_path", "")
        if root and path.startswith(root):
            path = path[len(root) :] or "/"
        self._in_flight += 1
        try:
            resp = await self._route(request.method, path.rstrip("/") or "/", request)
        except wire.ApiError as e:
            resp = _error(e)
        except Exception as e:  # noqa: BLE001 - an answer, never a crash
            resp = _error(wire.ApiError(500, f"internal error: {type(e).__name__}: {e}"))
        finally:
            self._in_flight -= 1
        # Which replica answered (the body is legible serve's, unchanged).
        resp.headers["x-legible-replica"] = self._replica
        return resp

    async def _body(self, request: Request) -> bytes:
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > self._max_body:
            raise wire.ApiError(413, f"request body larger than the limit of {self._max_body} bytes")
        body = await request.body()
        if len(body) > self._max_body:
            raise wire.ApiError(413, f"request body larger than the limit of {self._max_body} bytes")
        return body

    def _model(self, name: str, version: Optional[str]) -> wire.ModelInfo:
        m = self._info
        if name != m.name:
            raise wire.ApiError(404, f"unknown model '{name}' (models: {m.name})")
        if version and version != m.version:
            raise wire.ApiError(404, f"unknown version '{version}' of model '{name}' (versions: {m.version})")
        return m

    async def _route(self, method: str, path: str, request: Request) -> Response:
        parts = path.strip("/").split("/")
        get, post = method in ("GET", "HEAD"), method == "POST"

        def not_allowed() -> wire.ApiError:
            return wire.ApiError(405, f"method {method} is not allowed on {path}")

        if path == "/v1/act":
            if not post:
                raise not_allowed()
            return _json(200, await self._act_http(await self._body(request)))
        if path == "/v2":
            if not get:
                raise not_allowed()
            return _json(200, wire.server_metadata(self._info, get_threads()))
        if path in ("/v2/health/live", "/v2/health/ready"):
            if not get:
                raise not_allowed()
            return _json(200, {"live": True} if path.endswith("live") else {"ready": True})
        if len(parts) >= 3 and parts[:2] == ["v2", "models"]:
            name, rest = parts[2], parts[3:]
            version = None
            if len(rest) >= 2 and rest[0] == "versions":
                version, rest = rest[1], rest[2:]
            if rest == []:
                if not get:
                    raise not_allowed()
                return _json(200, self._model(name, version).metadata())
            if rest == ["ready"]:
                if not get:
                    raise not_allowed()
                self._model(name, version)
                return _json(200, {"ready": True})
            if rest == ["infer"]:
                if not post:
                    raise not_allowed()
                m = self._model(name, version)
                return _json(200, await self._infer_http(m, await self._body(request)))
        raise wire.ApiError(404, f"no route {method} {path}")

    async def _act_http(self, body: bytes) -> Any:
        m = self._info
        req = wire.parse_act(m, body)
        if req.model is not None and req.model != m.name:
            raise wire.ApiError(404, f"unknown model '{req.model}' (models: {m.name})")
        out, refs = await self._step(req.job, req.episodes, req.previous_actions)
        rows = [wire.act_row(out, r, req.names[r], refs[r]) for r in range(req.job.rows)]
        return rows[0] if req.single else {"results": rows}

    async def _infer_http(self, m: wire.ModelInfo, body: bytes) -> Any:
        req = wire.parse_infer(m, body)
        episodes: List[wire.Episode] = [None if e is None else ("server", e) for e in req.episodes]
        out, _ = await self._step(req.job, episodes, [None] * req.job.rows)
        return wire.infer_answer(m, req, out)

    # -- DeploymentHandle methods --

    def _states(self, states: Any) -> Tuple[np.ndarray, bool]:
        arr = np.asarray(states)
        want = self._set.state_dtype
        if arr.dtype != np.dtype(want):
            raise LegibleTypeError(
                f"states must have dtype {want} (the model's), got {arr.dtype}; legible never casts "
                f"silently: convert with states.astype(np.{want}) if the conversion is exact for your data"
            )
        single = arr.ndim == len(self._info.dims)
        if single:
            arr = arr[None]
        if arr.shape[0] == 0:
            raise LegibleValueError("states: the batch is empty")
        return np.ascontiguousarray(arr), single

    def _pursued(self, policy: Any, rows: int) -> np.ndarray:
        m = self._info

        def one(p: Any, what: str) -> int:
            if isinstance(p, str):
                try:
                    return m.policies.index(p)
                except ValueError:
                    raise LegibleValueError(
                        f"{what}: no policy '{p}' in set '{m.name}' (policies: {', '.join(m.policies)})"
                    ) from None
            if isinstance(p, (int, np.integer)) and not isinstance(p, bool):
                if 0 <= int(p) < m.n_policies:
                    return int(p)
                raise LegibleValueError(f"{what}: policy index {p} is out of range for {m.n_policies} policies")
            raise LegibleTypeError(f"{what}: policy must be a policy name (str) or an index (int)")

        if isinstance(policy, (str, int, np.integer)):
            return np.full(rows, one(policy, "policy"), dtype=np.int64)
        ps = [one(p, f"policy[{i}]") for i, p in enumerate(policy)]
        if len(ps) != rows:
            raise LegibleValueError(f"policy: {len(ps)} policies for {rows} states (give one, or one per state)")
        return np.asarray(ps, dtype=np.int64)

    @_tracked
    async def act(
        self,
        states: Any,
        policy: Any,
        alpha: Optional[float] = None,
        log_prior: Optional[np.ndarray] = None,
    ) -> ActAnswer:
        """:meth:`legible.PolicySet.act` through the replica's batcher:
        ``states`` ``[B, *state]`` (or one state), ``policy`` a name, an
        index or one per state, ``log_prior`` the observer's prior
        (log-probabilities ``[C]`` or ``[B, C]``; default the set's)."""
        arr, single = self._states(states)
        job = wire.Job(arr, self._pursued(policy, arr.shape[0]), self._info.check_alpha(alpha) if alpha is not None else None)
        if log_prior is not None:
            lp = np.asarray(log_prior, dtype=np.float64)
            job.log_prior = np.ascontiguousarray(np.broadcast_to(lp, (arr.shape[0], self._info.n_policies)))
        return _answer(await self._run(job), single, self._replica)

    @_tracked
    async def q_values(self, states: Any) -> np.ndarray:
        """Every policy's Q-values, float32 ``[C, B, A]`` (``[C, A]`` for
        one state), as :meth:`legible.PolicySet.q_values`."""
        arr, single = self._states(states)
        out = await self._run(wire.Job(arr, np.zeros(arr.shape[0], np.int64)))
        q = np.ascontiguousarray(np.transpose(out.q, (1, 0, 2)))
        return q[:, 0, :] if single else q

    @_tracked
    async def episode_step(
        self,
        states: Any,
        policy: Any,
        episode: Any = None,
        episode_state: Any = None,
        previous_action: Any = None,
        alpha: Optional[float] = None,
    ) -> ActAnswer:
        """One step of one episode per state, as ``/v1/act`` takes it:
        ``episode`` an id (one per state for a batch) for an episode the
        deployment keeps in its :class:`EpisodeStore`, or ``episode_state``
        the state the previous answer gave (client-carried; ``None`` or
        ``{}``: a new episode; the default when neither is given).
        ``previous_action``: the action the episode actually executed at
        its previous step, if not the one answered. The answer's
        ``episode_state`` (or ``episode``) goes with the next step."""
        arr, single = self._states(states)
        rows = arr.shape[0]

        def per_row(v: Any, name: str) -> List[Any]:
            if single:
                return [v]
            if v is None:
                return [None] * rows
            if isinstance(v, (list, tuple, np.ndarray)) and len(v) == rows:
                return list(v)
            raise LegibleValueError(f"{name}: give one per state ({rows}), got {type(v).__name__}")

        ids, carried = per_row(episode, "episode"), per_row(episode_state, "episode_state")
        prev = per_row(previous_action, "previous_action") if previous_action is not None else [None] * rows
        episodes: List[wire.Episode] = []
        for i, (eid, st) in enumerate(zip(ids, carried)):
            if eid is not None and st is not None:
                raise LegibleValueError(f"row {i}: give `episode` or `episode_state`, not both")
            if eid is not None:
                episodes.append(("server", wire._episode_id(str(eid), f"episode[{i}]")))
            else:
                episodes.append(("client", wire.state_from_json(st, f"episode_state[{i}]") if st else None))
        previous = [None if p is None else int(p) for p in prev]
        job = wire.Job(arr, self._pursued(policy, rows), self._info.check_alpha(alpha) if alpha is not None else None)
        out, refs = await self._step(job, episodes, previous)
        if episode is not None:
            return _answer(out, single, self._replica, episode=[r[1] if r else None for r in refs])
        states_out = [wire.state_to_json(r[1]) if r else None for r in refs]
        return _answer(out, single, self._replica, episode_state=states_out)

    def stats(self) -> Dict[str, Any]:
        """This replica's counters (``engine_calls``, ``requests``, ``rows``,
        ``largest_batch``), its id, pid, actor name and node."""
        return {
            **self._counts,
            "replica": self._replica,
            "pid": os.getpid(),
            "actor_name": self._actor_name,
            "node_id": ray.get_runtime_context().get_node_id(),
        }

    def metadata(self) -> Dict[str, Any]:
        """The model's KServe v2 metadata."""
        return self._info.metadata()


# -------------------------------------------------------------- builder --


class LegibleArgs(BaseModel):
    """The arguments of :func:`app` (``serve run legible.ray:app key=value
    ...``, or a Serve config file's ``args``)."""

    policies: Union[str, List[str]] = Field(description="a set file (.toml) or model files, as PolicySet.load takes")
    name: Optional[str] = Field(None, description="the model name in the KServe routes (default: the set's)")
    num_replicas: int = Field(1, ge=1, description="replicas (ignored when autoscaling_config is given)")
    autoscaling_config: Optional[Dict[str, Any]] = Field(
        None, description="Serve's autoscaling_config (min_replicas, max_replicas, target_ongoing_requests, ...)"
    )
    num_cpus: float = Field(1.0, gt=0, description="CPUs each replica reserves (fractions allowed)")
    max_batch_size: int = Field(16, ge=1, description="most requests in one engine call (@serve.batch)")
    batch_wait_timeout_s: float = Field(0.0, ge=0, description="how long a batch waits for more requests")
    max_ongoing_requests: int = Field(128, ge=1, description="requests a replica takes at once")
    max_request_rows: int = Field(64, ge=1, description="most states in one request")
    threads: int = Field(1, ge=1, description="engine threads per call")
    max_episodes: int = Field(100_000, ge=1, description="server-side episodes kept")
    episode_ttl_s: float = Field(900.0, gt=0, description="an idle server-side episode is forgotten after this")
    episode_lease_s: float = Field(30.0, gt=0, description="a step whose replica died frees its episode after this")
    store_name: Optional[str] = Field(None, description="the EpisodeStore actor's name")
    max_body_bytes: int = Field(4 * 1024 * 1024, ge=1, description="largest request body (413 beyond)")
    inline: bool = Field(True, description="a lone one-row request on an idle replica skips the batch queue")
    route_prefix: str = Field("/", description="where the HTTP routes start")


def _resolve(p: str) -> str:
    return os.path.abspath(p) if os.path.exists(p) else p


def app(args: LegibleArgs) -> "serve.Application":
    """The Serve application: ``serve run legible.ray:app
    policies=models/cartpole-targets/set.toml [num_replicas=2 ...]``."""
    if isinstance(args, dict):  # a plain dict from Python callers
        args = LegibleArgs(**args)
    policies = [_resolve(p) for p in args.policies] if isinstance(args.policies, list) else _resolve(args.policies)
    opts: Dict[str, Any] = {
        "ray_actor_options": {"num_cpus": args.num_cpus},
        "max_ongoing_requests": max(args.max_ongoing_requests, args.max_batch_size),
    }
    if args.autoscaling_config:
        opts["autoscaling_config"] = args.autoscaling_config
    else:
        opts["num_replicas"] = args.num_replicas
    deployment: Any = LegibleDeployment
    return deployment.options(**opts).bind(
        policies=policies,
        name=args.name,
        max_batch_size=args.max_batch_size,
        batch_wait_timeout_s=args.batch_wait_timeout_s,
        max_request_rows=args.max_request_rows,
        threads=args.threads,
        max_episodes=args.max_episodes,
        episode_ttl_s=args.episode_ttl_s,
        episode_lease_s=args.episode_lease_s,
        store_name=args.store_name,
        max_body_bytes=args.max_body_bytes,
        inline=args.inline,
    )


def build(policies: Union[str, List[str]], **kwargs: Any) -> "serve.Application":
    """:func:`app` from keyword arguments: ``serve.run(legible.ray.build(SET,
    num_replicas=2))``."""
    return app(LegibleArgs(policies=policies, **kwargs))


# ------------------------------------------------------------- Ray Data --


class BatchPredictor:
    """A callable class for ``Dataset.map_batches``: each batch of states
    through the engine, in-process, once per batch::

        ds = ray.data.from_numpy(states)            # the column "data"
        out = ds.map_batches(
            legible.ray.BatchPredictor,
            fn_constructor_kwargs={"policies": "models/cartpole-targets/set.toml", "policy": "left"},
            batch_size=4096, concurrency=2, batch_format="numpy",
        )

    With a pursued ``policy`` (a name or index; or ``policy_column``, a
    column of one per row) it adds ``action``, ``greedy_action``,
    ``posterior`` (``[C]`` per row), ``legibility`` and ``q_values``
    (``[C, A]`` per row); without one, the state-only outputs of KServe:
    ``q_values``, ``greedy_actions`` (``[C]``) and ``posteriors``
    (``[A, C]``: the posterior over the policies for each candidate
    action). The states column is ``column``, else ``data`` (what
    ``from_numpy`` names it), ``state``, or the only column. States must
    have the set's dtype unless ``cast=True``. ``alpha``, ``observer`` as
    :meth:`legible.PolicySet.act`; ``threads`` engine threads per call.
    """

    def __init__(
        self,
        policies: Union[str, Sequence[str]],
        policy: Union[str, int, None] = None,
        policy_column: Optional[str] = None,
        alpha: Optional[float] = None,
        observer: Any = None,
        column: Optional[str] = None,
        cast: bool = False,
        threads: int = 1,
        keep_states: bool = True,
    ):
        if policy is not None and policy_column is not None:
            raise LegibleValueError("BatchPredictor: give `policy` or `policy_column`, not both")
        set_threads(threads)
        self.policies = PolicySet.load(policies)
        self.policy = policy
        self.policy_column = policy_column
        self.alpha = alpha
        self.observer = observer
        self.column = column
        self.cast = cast
        self.keep_states = keep_states

    def _column(self, names: Sequence[str]) -> str:
        if self.column is not None:
            if self.column not in names:
                raise LegibleValueError(f"BatchPredictor: no column '{self.column}' (columns: {', '.join(names)})")
            return self.column
        for c in ("data", "state"):
            if c in names:
                return c
        if len(names) == 1:
            return names[0]
        raise LegibleValueError(
            f"BatchPredictor: which column holds the states? Give column= (columns: {', '.join(names)})"
        )

    def __call__(self, batch: Any) -> Dict[str, np.ndarray]:
        if hasattr(batch, "to_dict") and hasattr(batch, "columns"):  # a pandas DataFrame
            batch = {c: np.stack(batch[c].to_numpy()) if batch[c].dtype == object else batch[c].to_numpy() for c in batch.columns}
        names = list(batch.keys())
        col = self._column(names)
        states = np.asarray(batch[col])
        want = np.dtype(self.policies.state_dtype)
        if states.dtype != want:
            if not self.cast:
                raise LegibleTypeError(
                    f"BatchPredictor: column '{col}' has dtype {states.dtype}, the set takes {want}; "
                    "pass cast=True to convert (legible never casts silently)"
                )
            states = states.astype(want)
        states = np.ascontiguousarray(states)
        out: Dict[str, Any] = dict(batch) if self.keep_states else {}
        if self.policy is None and self.policy_column is None and self.policies.num_policies > 1:
            r = self.policies.act(states, 0, alpha=self.alpha, observer=self.observer)
            q = np.ascontiguousarray(np.transpose(r.q_values, (1, 0, 2)))
            out["q_values"] = q
            out["greedy_actions"] = np.argmax(q, axis=2)
            out["posteriors"] = np.ascontiguousarray(np.transpose(r.posteriors, (0, 2, 1)))
            return out
        if self.policy_column is not None:
            pursued: Any = [p.item() if hasattr(p, "item") else p for p in batch[self.policy_column]]
        else:
            pursued = 0 if self.policy is None else self.policy
        r = self.policies.act(states, pursued, alpha=self.alpha, observer=self.observer)
        out["action"] = r.actions
        out["greedy_action"] = r.greedy_actions
        out["posterior"] = r.posterior
        out["legibility"] = r.legibility
        out["q_values"] = np.ascontiguousarray(np.transpose(r.q_values, (1, 0, 2)))
        return out


def legibility(
    ds: "ray.data.Dataset",
    policies: Union[str, Sequence[str]],
    policy: Union[str, int, None] = None,
    policy_column: Optional[str] = None,
    episode_column: Optional[str] = None,
    batch_size: int = 4096,
    concurrency: Union[int, Tuple[int, int]] = 1,
    num_cpus: float = 1.0,
    **kwargs: Any,
) -> float:
    """The paper's legibility ``L = E[P^H(pi_R | s, a)]`` of the legible
    actions over a dataset of states, in one call: every episode weighted
    equally when ``episode_column`` names each row's episode (each
    transition ``1/|episode|`` within it), else every state equally.
    Other keyword arguments go to :class:`BatchPredictor`."""
    kw = dict(kwargs, policies=policies, policy=policy, policy_column=policy_column, keep_states=False)
    if policy is None and policy_column is None:
        raise LegibleValueError("legibility: give the pursued `policy` (or `policy_column`)")
    keep = [c for c in (episode_column,) if c is not None]

    scored = ds.map_batches(
        _Scorer,
        fn_constructor_kwargs={"kw": kw, "keep": keep},
        batch_size=batch_size,
        concurrency=concurrency,
        num_cpus=num_cpus,
        batch_format="numpy",
    )
    if episode_column is None:
        mean: Any = scored.mean("legibility")
        return float(mean)
    per_episode: Any = scored.groupby(episode_column).mean("legibility")
    return float(per_episode.mean("mean(legibility)"))


class _Scorer:
    """:class:`BatchPredictor` keeping only the legibility column (and the
    episode column), for :func:`legibility`."""

    def __init__(self, kw: Dict[str, Any], keep: List[str]):
        self.predict = BatchPredictor(**kw)
        self.keep = keep

    def __call__(self, batch: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        out = self.predict(batch)
        res = {"legibility": out["legibility"].astype(np.float64)}
        for k in self.keep:
            res[k] = batch[k]
        return res


__all__ = [
    "ActAnswer",
    "BatchPredictor",
    "EpisodeStore",
    "LegibleArgs",
    "LegibleDeployment",
    "STORE_NAMESPACE",
    "app",
    "build",
    "episode_store",
    "legibility",
]
