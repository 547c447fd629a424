//! What both protocols share once a request is parsed: the [`Inference`]
//! (rows of states, pursued policies, alpha, episodes), run through the
//! episode store and the queue to per-row [`RowResult`]s.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use axum::http::StatusCode;
use candle_core::DType;
use tokio::sync::oneshot;

use super::batcher::{Job, Queue, StateData, SubmitError};
use super::config::ServerConfig;
use super::episodes::{EpisodeState, EpisodeStore, Resume, MAX_EPISODE_ID_BYTES};
use super::metrics::Metrics;
use super::reply::ApiError;
use super::sequence::Sequence;
use legible_head::{Belief, LegibilityHead, ObserverModel, SequentialObserver};
use legible_policy::PolicySet;

/// What the routes need to know about the set (the engine thread owns it).
#[derive(Debug, Clone)]
pub struct ModelInfo {
    pub name: String,
    pub policies: Vec<String>,
    pub n_actions: usize,
    pub dtype: DType,
    pub dims: Vec<usize>,
    pub alpha: f64,
    pub observer: ObserverModel,
    /// The set's prior as a belief (uniform when it has none).
    pub prior: Belief,
    pub sequential: SequentialObserver,
    pub form: &'static str,
}

impl ModelInfo {
    pub fn of(set: &PolicySet) -> legible_policy::Result<ModelInfo> {
        let s = set.settings();
        let prior = match &s.prior {
            Some(p) => Belief::from_probs(p)?,
            None => Belief::uniform(set.n_policies()),
        };
        Ok(ModelInfo {
            name: set.name().to_string(),
            policies: set.policies().to_vec(),
            n_actions: set.n_actions(),
            dtype: set.state().dtype,
            dims: set.state().dims.clone(),
            alpha: s.head.alpha(),
            observer: s.head.observer(),
            prior,
            sequential: SequentialObserver::new(s.head, s.forgetting)?,
            form: set.form().describe(),
        })
    }

    pub fn n_policies(&self) -> usize {
        self.policies.len()
    }

    /// The index of policy `name`, or a 400 listing the set's policies.
    pub fn policy(&self, name: &str, what: &str) -> Result<usize, ApiError> {
        self.policies.iter().position(|p| p == name).ok_or_else(|| {
            ApiError::bad_request(format!(
                "{what}: no policy '{name}' in set '{}' (policies: {})",
                self.name,
                self.policies.join(", ")
            ))
        })
    }

    /// A request's alpha, checked, or the set's default.
    pub fn alpha(&self, alpha: Option<f64>) -> Result<f64, ApiError> {
        match alpha {
            None => Ok(self.alpha),
            Some(a) if a > MAX_REQUEST_ALPHA => Err(ApiError::bad_request(format!(
                "alpha: {a:e} is past the largest a request may ask for, {MAX_REQUEST_ALPHA:e} \
                 (beyond it the Q-values no longer count)"
            ))),
            Some(a) => LegibilityHead::new(self.observer, a)
                .map(|h| h.alpha())
                .map_err(|e| ApiError::bad_request(format!("alpha: {e}"))),
        }
    }
}

/// Everything the routes share.
pub struct AppState {
    pub config: ServerConfig,
    pub model: ModelInfo,
    /// The version this state serves, and every version of its name (for
    /// the metadata's `versions`).
    pub version: String,
    pub versions: Vec<String>,
    pub queue: Queue,
    /// Server-side episodes by `episode` id.
    pub episodes: Arc<EpisodeStore>,
    /// Triton sequences by `sequence_id` (reaped after
    /// `max_sequence_idle_us`).
    pub sequences: Arc<EpisodeStore>,
    /// A lone request's way past the queue (`worker::Inline`).
    pub inline: super::worker::Inline,
    pub metrics: Arc<Metrics>,
    /// False once shutdown has begun (one flag for every model).
    pub ready: Arc<AtomicBool>,
    /// `--bench-echo`'s canned answer.
    pub echo: std::sync::OnceLock<super::binary::EncodedReply>,
}

/// The largest `alpha` a request may set (the set file's own is not bound):
/// past it the legibility term outweighs any Q-value difference a network
/// makes, so a larger one is a client's mistake, not a setting.
pub const MAX_REQUEST_ALPHA: f64 = 1e6;

/// How one row takes part in an episode.
#[derive(Debug, Clone)]
pub enum Episode {
    None,
    /// Server-side, by id.
    Server(String),
    /// Client-carried: the state the previous response gave back (`None`
    /// for the first step).
    Client(Option<Box<EpisodeState>>),
    /// A Triton sequence (the request's `sequence_id` parameters).
    Sequence(Sequence),
}

impl Episode {
    /// A server-side episode by `id`; `what` names the request field for a
    /// 400 when the id is empty or longer than [`MAX_EPISODE_ID_BYTES`].
    pub(crate) fn server(id: String, what: &str) -> Result<Episode, ApiError> {
        if id.is_empty() {
            return Err(ApiError::bad_request(format!("{what}: empty episode id")));
        }
        if id.len() > MAX_EPISODE_ID_BYTES {
            return Err(ApiError::bad_request(format!(
                "{what}: the episode id is {} bytes; at most {MAX_EPISODE_ID_BYTES}",
                id.len()
            )));
        }
        Ok(Episode::Server(id))
    }
}

/// One parsed request, either protocol.
#[derive(Debug)]
pub struct Inference {
    pub rows: usize,
    pub states: StateData,
    pub pursued: Vec<usize>,
    pub alpha: f64,
    /// One per row.
    pub episodes: Vec<Episode>,
    /// The action each row's episode executed at its previous step, if the
    /// client says (else the one the server returned is assumed).
    pub previous_actions: Vec<Option<u32>>,
    /// No pursued policy (a KServe request without `policy`): the answer
    /// is about every policy; no episode.
    pub state_only: bool,
    /// Whether the answer carries every action's posterior
    /// ([`RowResult::posteriors`]).
    pub posteriors: bool,
}

/// The episode part of a row's answer.
#[derive(Debug, Clone)]
pub enum EpisodeOut {
    Server { id: String, step: u64 },
    Client(Box<EpisodeState>),
}

#[derive(Debug, Clone)]
pub struct RowResult {
    pub action: u32,
    pub greedy: u32,
    /// `[C]` for the returned action.
    pub posterior: Vec<f32>,
    pub legibility: f32,
    /// `[C * A]`.
    pub q: Vec<f32>,
    /// `P^H(pi | s, a)` for every action, `[C * A]`, when the request asked
    /// for `posteriors` (else empty).
    pub posteriors: Vec<f32>,
    pub episode: Option<EpisodeOut>,
}

/// Releases checked-out episodes and sequences on every path out of
/// [`run`] (errors, timeouts, a client that hung up and dropped the future).
#[derive(Default)]
struct Checkouts {
    held: Vec<(Arc<EpisodeStore>, String)>,
}

impl Drop for Checkouts {
    fn drop(&mut self) {
        for (store, id) in &self.held {
            store.release(id);
        }
    }
}

/// Runs a parsed request: episodes' priors, the queue, the engine, the
/// episodes' new states. Counted in the model's statistics as a success
/// or a failure, with its time.
pub async fn run(app: &AppState, inf: Inference) -> Result<Vec<RowResult>, ApiError> {
    let start = Instant::now();
    let result = run_counted(app, inf).await;
    let stats = &app.metrics.stats;
    match &result {
        Ok(_) => stats.success.add(start.elapsed()),
        Err(_) => stats.fail.add(start.elapsed()),
    }
    result
}

async fn run_counted(app: &AppState, inf: Inference) -> Result<Vec<RowResult>, ApiError> {
    let m = &app.model;
    let (c, a) = (m.n_policies(), m.n_actions);
    let max = app.config.max_batch;
    if inf.rows > max {
        return Err(ApiError::bad_request(format!(
            "{} states in one request, more than max_batch = {max}: split the request",
            inf.rows
        )));
    }
    let mut checkouts = Checkouts::default();
    let mut states: Vec<Option<EpisodeState>> = Vec::with_capacity(inf.rows);
    for (row, ep) in inf.episodes.iter().enumerate() {
        let taken = inf.previous_actions.get(row).copied().flatten();
        let mut st = match ep {
            Episode::None => {
                states.push(None);
                continue;
            }
            Episode::Server(id) => {
                let st = app.episodes.checkout(id, &m.prior).map_err(|_| {
                    ApiError::new(
                        StatusCode::CONFLICT,
                        format!("episode '{id}' is in use by another request: send an episode's steps one at a time"),
                    )
                })?;
                checkouts.held.push((app.episodes.clone(), id.clone()));
                st
            }
            Episode::Sequence(seq) => {
                let busy = || {
                    ApiError::new(
                        StatusCode::CONFLICT,
                        format!(
                            "sequence {} is in use by another request: send a sequence's steps one at a time",
                            seq.id
                        ),
                    )
                };
                let st = if seq.start {
                    app.sequences.start(&seq.key, &m.prior).map_err(|_| busy())?
                } else {
                    app.sequences.resume(&seq.key).map_err(|e| match e {
                        Resume::Busy => busy(),
                        Resume::NotStarted => {
                            seq.not_started(&m.name, app.sequences.ttl().as_micros() as u64)
                        }
                    })?
                };
                checkouts.held.push((app.sequences.clone(), seq.key.clone()));
                st
            }
            Episode::Client(Some(st)) => {
                st.check(c, a)
                    .map_err(|e| ApiError::bad_request(format!("row {row}: {e}")))?;
                (**st).clone()
            }
            Episode::Client(None) => EpisodeState::new(m.prior.clone()),
        };
        st.advance(&m.sequential, a, taken)
            .map_err(|e| ApiError::bad_request(format!("row {row}: {e}")))?;
        states.push(Some(st));
    }
    let priors: Vec<Belief> = (0..inf.rows)
        .map(|r| match states.get(r) {
            Some(Some(st)) => st.belief.clone(),
            _ => m.prior.clone(),
        })
        .collect();

    let (tx, rx) = oneshot::channel();
    let job = Job {
        rows: inf.rows,
        states: inf.states,
        pursued: inf.pursued.clone(),
        priors,
        alpha: inf.alpha,
        posteriors: inf.posteriors,
        enqueued: Instant::now(),
        reply: tx,
    };
    // A lone request on an idle engine runs here, on its own task.
    if let Some(result) = app.inline.try_run(&job) {
        return finish_rows(app, &inf.episodes, inf.posteriors, states, checkouts, result);
    }
    match app.queue.submit(job) {
        Ok(()) => {}
        Err(SubmitError::Full) => {
            return Err(ApiError::unavailable(
                format!(
                    "the queue is full ({} requests waiting): retry later",
                    app.config.max_queue
                ),
                1,
            ))
        }
        Err(SubmitError::Closed) => return Err(ApiError::unavailable("the server is shutting down", 1)),
    }
    app.metrics.in_flight.fetch_add(1, Ordering::Relaxed);
    let waited = tokio::time::timeout(app.config.request_timeout(), rx).await;
    app.metrics.in_flight.fetch_sub(1, Ordering::Relaxed);
    let out = match waited {
        Err(_) => {
            return Err(ApiError::new(
                StatusCode::GATEWAY_TIMEOUT,
                format!(
                    "no answer from the engine within {} ms",
                    app.config.request_timeout_ms
                ),
            ))
        }
        Ok(Err(_)) => return Err(ApiError::internal("the engine dropped the request")),
        Ok(Ok(result)) => result,
    };
    finish_rows(app, &inf.episodes, inf.posteriors, states, checkouts, out)
}

/// The engine's answer as per-row results, each row's episode recorded
/// and stored (or freed, for a sequence's end).
fn finish_rows(
    app: &AppState,
    episodes: &[Episode],
    posteriors: bool,
    states: Vec<Option<EpisodeState>>,
    mut checkouts: Checkouts,
    result: super::batcher::JobResult,
) -> Result<Vec<RowResult>, ApiError> {
    let (c, a) = (app.model.n_policies(), app.model.n_actions);
    let out = match result {
        Err(e) => {
            let status = if e.user {
                StatusCode::BAD_REQUEST
            } else {
                StatusCode::INTERNAL_SERVER_ERROR
            };
            return Err(ApiError::new(status, e.message));
        }
        Ok(out) => out,
    };

    let mut results = Vec::with_capacity(episodes.len());
    for (r, st) in states
        .into_iter()
        .chain(std::iter::repeat(None))
        .take(episodes.len())
        .enumerate()
    {
        let q = out.q[r * c * a..(r + 1) * c * a].to_vec();
        let action = out.action[r];
        let episode = st.map(|mut st| {
            st.record(q.clone(), action);
            match &episodes[r] {
                Episode::Server(id) => {
                    let step = st.step;
                    app.episodes.finish(id, st);
                    EpisodeOut::Server { id: id.clone(), step }
                }
                Episode::Sequence(seq) => {
                    let step = st.step;
                    if seq.end {
                        // Answered: the sequence is over, its belief freed.
                        app.sequences.end(&seq.key);
                    } else {
                        app.sequences.finish(&seq.key, st);
                    }
                    EpisodeOut::Server {
                        id: seq.id.clone(),
                        step,
                    }
                }
                _ => EpisodeOut::Client(Box::new(st)),
            }
        });
        results.push(RowResult {
            action,
            greedy: out.greedy[r],
            posterior: out.posterior[r * c..(r + 1) * c].to_vec(),
            legibility: out.legibility[r],
            q,
            posteriors: if posteriors {
                out.posteriors[r * c * a..(r + 1) * c * a].to_vec()
            } else {
                Vec::new()
            },
            episode,
        });
    }
    // Finished episodes are stored and released; nothing left to undo.
    checkouts.held.clear();
    Ok(results)
}

/// Whether the server is still taking requests.
pub fn is_ready(app: &AppState) -> bool {
    app.ready.load(Ordering::Relaxed)
}
