//! Episodes for the sequential observer.
//!
//! An episode's [`EpisodeState`] is the observer's belief over the policies
//! plus the one observation not yet folded into it: the observer's
//! Q-values in the last state and the action the server returned there.
//! The next request of the episode folds it in, with the action the client
//! says it actually executed (`previous_action`) or, by default, the one
//! the server returned. Deferring the update by one step is what lets a
//! robot that overrode the server's action (a safety stop, a sampled
//! action) keep the observer's belief true to what was seen.
//!
//! The state lives either in the server's [`EpisodeStore`] (keyed by an
//! episode id, bounded in count with LRU eviction and a time-to-live) or
//! with the client, which gets it back in every response and sends it
//! with the next request, so that replicas behind a load balancer stay
//! stateless. See the README's "Episodes" section for when to use which.

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::metrics::StoreCounters;
use legible_head::{Belief, SequentialObserver};
use legible_policy::{Error, Result};

/// The longest episode id the server keeps, in bytes (UTF-8): ids are held
/// for the episode's life, so one request cannot park megabytes in the store.
pub const MAX_EPISODE_ID_BYTES: usize = 256;

/// One episode's observer state (plain data: the client-carried form is
/// this, as JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeState {
    /// Steps answered so far.
    pub step: u64,
    /// The belief over the policies, every observation but `pending` in it.
    pub belief: Belief,
    /// The last step's observation, folded in by the next request.
    pub pending: Option<Pending>,
}

/// The observation of one step, not yet in the belief.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pending {
    /// The observer's Q-values in that state, `[C, A]` row-major.
    pub q: Vec<f32>,
    /// The action the server returned.
    pub action: u32,
}

impl EpisodeState {
    pub fn new(prior: Belief) -> Self {
        EpisodeState {
            step: 0,
            belief: prior,
            pending: None,
        }
    }

    /// Folds the pending observation into the belief, with `taken` (the
    /// action the client executed) or else the action the server returned.
    /// A `taken` with nothing pending (a new episode) is ignored. Checks a
    /// client-carried state against the set; unchanged on error.
    pub fn advance(
        &mut self,
        observer: &SequentialObserver,
        n_actions: usize,
        taken: Option<u32>,
    ) -> Result<()> {
        let c = self.belief.n_policies();
        if let Some(why) = self.belief.problem(c) {
            return Err(Error::argument("episode_state", format!("belief: {why}")));
        }
        if let Some(p) = &self.pending {
            let action = taken.unwrap_or(p.action) as usize;
            if action >= n_actions {
                let what = if taken.is_some() {
                    "previous_action"
                } else {
                    "episode_state"
                };
                return Err(Error::argument(
                    what,
                    format!("action {action} out of range for {n_actions} actions"),
                ));
            }
            let mut belief = self.belief.clone();
            observer
                .observe(&mut belief, &p.q, n_actions, action)
                .map_err(|e| Error::argument("episode_state", e.to_string()))?;
            self.belief = belief;
            self.pending = None;
        }
        Ok(())
    }

    /// Records this step's observation (Q-values `[C, A]`, returned action).
    pub fn record(&mut self, q: Vec<f32>, action: u32) {
        self.pending = Some(Pending { q, action });
        self.step += 1;
    }

    /// Checks that a client-carried state fits a set of `c` policies.
    pub fn check(&self, c: usize, a: usize) -> Result<()> {
        if let Some(why) = self.belief.problem(c) {
            return Err(Error::argument("episode_state", format!("belief: {why}")));
        }
        if let Some(p) = &self.pending {
            if p.q.len() != c * a {
                return Err(Error::argument(
                    "episode_state",
                    format!(
                        "pending.q has {} values, the set has {c} policies x {a} actions",
                        p.q.len()
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Why an episode could not be checked out.
#[derive(Debug)]
pub struct Busy;

/// Why a sequence could not be resumed ([`EpisodeStore::resume`]).
#[derive(Debug, PartialEq, Eq)]
pub enum Resume {
    /// Another request holds it.
    Busy,
    /// Not held: never started, ended, reaped when idle, or evicted.
    NotStarted,
}

struct Entry {
    state: EpisodeState,
    last_used: Instant,
    tick: u64,
    busy: bool,
}

#[derive(Default)]
struct Inner {
    map: HashMap<String, Entry>,
    /// Use order: tick -> id. The first entry is the least recently used,
    /// which is also the one that expires first.
    order: BTreeMap<u64, String>,
    tick: u64,
}

/// Server-side episodes: at most `max` entries, each forgotten `ttl` after
/// its last use; the least recently used one goes when a new one needs room.
/// `infer` keeps two: the `episode` ids' (created on first use) and the
/// Triton sequences' ([`start`](Self::start) / [`resume`](Self::resume) /
/// [`end`](Self::end): never created implicitly).
pub struct EpisodeStore {
    inner: Mutex<Inner>,
    ttl: Duration,
    max: usize,
    counters: Arc<StoreCounters>,
}

impl EpisodeStore {
    /// A store counting into `counters` (its size, and what it forgot).
    pub fn new(max: usize, ttl: Duration, counters: Arc<StoreCounters>) -> Self {
        EpisodeStore {
            inner: Mutex::default(),
            ttl,
            max: max.max(1),
            counters,
        }
    }

    /// How long an idle entry is kept.
    pub fn ttl(&self) -> Duration {
        self.ttl
    }

    /// Starts `id` anew (a sequence's START): a fresh state from `prior`,
    /// checked out, whether or not `id` was held. `Busy` if another request
    /// holds it.
    pub fn start(&self, id: &str, prior: &Belief) -> std::result::Result<EpisodeState, Busy> {
        let now = Instant::now();
        let mut g = self.lock();
        self.sweep(&mut g, now);
        let inner = &mut *g;
        if let Some(e) = inner.map.get(id) {
            if e.busy {
                return Err(Busy);
            }
            let tick = e.tick;
            inner.order.remove(&tick);
            inner.map.remove(id);
        }
        let state = EpisodeState::new(prior.clone());
        self.insert(inner, id, state.clone(), now, true);
        Ok(state)
    }

    /// Continues `id` (a sequence's later step), never creating it: its
    /// state, checked out; `NotStarted` if it is not held (never started,
    /// ended, idle past the TTL, or evicted).
    pub fn resume(&self, id: &str) -> std::result::Result<EpisodeState, Resume> {
        self.take(id, None)
    }

    /// Forgets `id` (a sequence's END, once answered).
    pub fn end(&self, id: &str) {
        let mut g = self.lock();
        let inner = &mut *g;
        if let Some(e) = inner.map.remove(id) {
            inner.order.remove(&e.tick);
            self.counters.ended.fetch_add(1, Ordering::Relaxed);
        }
        self.counters.size.store(inner.map.len(), Ordering::Relaxed);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Takes episode `id` for one request: its state, or a new one from
    /// `prior` if unknown or expired. `Busy` if another request holds it.
    pub fn checkout(&self, id: &str, prior: &Belief) -> std::result::Result<EpisodeState, Busy> {
        self.take(id, Some(prior)).map_err(|_| Busy)
    }

    /// [`checkout`](Self::checkout) with a `prior` (unknown or expired:
    /// a new episode from it), [`resume`](Self::resume) without one
    /// (unknown or expired: `NotStarted`, the expired entry reaped).
    fn take(&self, id: &str, prior: Option<&Belief>) -> std::result::Result<EpisodeState, Resume> {
        let now = Instant::now();
        let mut g = self.lock();
        self.sweep(&mut g, now);
        let inner = &mut *g;
        inner.tick += 1;
        let tick = inner.tick;
        let Some(e) = inner.map.get_mut(id) else {
            let prior = prior.ok_or(Resume::NotStarted)?;
            let state = EpisodeState::new(prior.clone());
            self.insert(inner, id, state.clone(), now, true);
            return Ok(state);
        };
        if e.busy {
            return Err(Resume::Busy);
        }
        // Past the TTL but not swept yet (the sweep stops at a busy entry).
        if now.duration_since(e.last_used) > self.ttl {
            self.counters.expired.fetch_add(1, Ordering::Relaxed);
            let Some(prior) = prior else {
                let old = e.tick;
                inner.order.remove(&old);
                inner.map.remove(id);
                self.counters.size.store(inner.map.len(), Ordering::Relaxed);
                return Err(Resume::NotStarted);
            };
            e.state = EpisodeState::new(prior.clone());
        }
        inner.order.remove(&e.tick);
        inner.order.insert(tick, id.to_string());
        e.tick = tick;
        e.last_used = now;
        e.busy = true;
        Ok(e.state.clone())
    }

    /// Stores the episode's new state and releases it.
    pub fn finish(&self, id: &str, state: EpisodeState) {
        let now = Instant::now();
        let mut g = self.lock();
        let inner = &mut *g;
        match inner.map.get_mut(id) {
            Some(e) => {
                inner.tick += 1;
                inner.order.remove(&e.tick);
                inner.order.insert(inner.tick, id.to_string());
                e.tick = inner.tick;
                e.state = state;
                e.busy = false;
                e.last_used = now;
            }
            // Evicted while the request ran: put it back.
            None => self.insert(inner, id, state, now, false),
        }
    }

    /// Releases the episode unchanged (the request failed or was dropped).
    pub fn release(&self, id: &str) {
        if let Some(e) = self.lock().map.get_mut(id) {
            e.busy = false;
        }
    }

    /// Episodes held (the tests' view; `legible_episodes` in the metrics).
    #[cfg(test)]
    fn len(&self) -> usize {
        self.lock().map.len()
    }

    fn insert(&self, inner: &mut Inner, id: &str, state: EpisodeState, now: Instant, busy: bool) {
        while inner.map.len() >= self.max {
            let Some((_, old)) = inner.order.pop_first() else {
                break;
            };
            inner.map.remove(&old);
            self.counters.evicted.fetch_add(1, Ordering::Relaxed);
        }
        inner.tick += 1;
        let tick = inner.tick;
        inner.order.insert(tick, id.to_string());
        inner.map.insert(
            id.to_string(),
            Entry {
                state,
                last_used: now,
                tick,
                busy,
            },
        );
        self.counters.size.store(inner.map.len(), Ordering::Relaxed);
    }

    /// Drops expired episodes, oldest first (use order is expiry order).
    fn sweep(&self, inner: &mut Inner, now: Instant) {
        while let Some((&tick, id)) = inner.order.first_key_value() {
            let expired = inner
                .map
                .get(id)
                .is_none_or(|e| !e.busy && now.duration_since(e.last_used) > self.ttl);
            if !expired {
                break;
            }
            let id = id.clone();
            inner.order.remove(&tick);
            inner.map.remove(&id);
            self.counters.expired.fetch_add(1, Ordering::Relaxed);
        }
        self.counters.size.store(inner.map.len(), Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use legible_head::{LegibilityHead, ObserverModel};

    fn store(max: usize, ttl_ms: u64) -> EpisodeStore {
        EpisodeStore::new(max, Duration::from_millis(ttl_ms), Arc::default())
    }

    #[test]
    fn checkout_is_exclusive_and_finish_stores() {
        let s = store(10, 60_000);
        let prior = Belief::uniform(2);
        let mut st = s.checkout("a", &prior).unwrap();
        assert!(s.checkout("a", &prior).is_err(), "busy");
        st.record(vec![1.0, 0.0, 0.0, 1.0], 0);
        s.finish("a", st);
        assert_eq!(s.checkout("a", &prior).unwrap().step, 1);
        s.release("a");
        assert_eq!(s.checkout("a", &prior).unwrap().step, 1);
    }

    #[test]
    fn least_recently_used_is_evicted_and_expired_ones_restart() {
        let s = store(2, 60_000);
        let prior = Belief::uniform(2);
        for id in ["a", "b"] {
            let mut st = s.checkout(id, &prior).unwrap();
            st.record(vec![0.0; 4], 0);
            s.finish(id, st);
        }
        s.release("a");
        let _ = s.checkout("a", &prior).map(|st| s.finish("a", st)); // "a" is now the most recent
        let st = s.checkout("c", &prior).unwrap();
        s.finish("c", st);
        assert_eq!(s.len(), 2);
        assert_eq!(s.checkout("a", &prior).unwrap().step, 1, "a survived");
        s.release("a");
        assert_eq!(s.checkout("b", &prior).unwrap().step, 0, "b was evicted");
        let short = store(10, 1);
        let mut st = short.checkout("x", &prior).unwrap();
        st.record(vec![0.0; 4], 0);
        short.finish("x", st);
        std::thread::sleep(Duration::from_millis(5));
        assert_eq!(short.checkout("x", &prior).unwrap().step, 0, "expired");
    }

    #[test]
    fn sequences_start_resume_end_and_are_never_created_by_a_step() {
        let s = store(10, 60_000);
        let prior = Belief::uniform(2);
        assert_eq!(s.resume("q").unwrap_err(), Resume::NotStarted);
        let mut st = s.start("q", &prior).unwrap();
        assert!(s.start("q", &prior).is_err(), "busy while checked out");
        assert_eq!(s.resume("q").unwrap_err(), Resume::Busy);
        st.record(vec![0.0; 4], 1);
        s.finish("q", st);
        let st = s.resume("q").unwrap();
        assert_eq!(st.step, 1);
        s.finish("q", st);
        // A new START resets it.
        assert_eq!(s.start("q", &prior).unwrap().step, 0);
        s.release("q");
        s.end("q");
        assert_eq!(s.resume("q").unwrap_err(), Resume::NotStarted, "ended");
        assert_eq!(s.counters.ended.load(Ordering::Relaxed), 1);
        // Idle past the TTL: reaped, and a later step is refused.
        let short = store(10, 1);
        let st = short.start("r", &prior).unwrap();
        short.finish("r", st);
        std::thread::sleep(Duration::from_millis(5));
        assert_eq!(short.resume("r").unwrap_err(), Resume::NotStarted, "reaped");
        assert_eq!(short.counters.expired.load(Ordering::Relaxed), 1);
        assert_eq!(short.len(), 0);
    }

    #[test]
    fn advance_folds_the_pending_step_with_the_taken_action() {
        let head = LegibilityHead::new(ObserverModel::Boltzmann { tau: 1.0 }, 1.0).unwrap();
        let obs = SequentialObserver::new(head, 1.0).unwrap();
        // Policy 0 prefers action 0, policy 1 action 1.
        let q = vec![2.0, 0.0, 0.0, 2.0];
        let mut returned = EpisodeState::new(Belief::uniform(2));
        returned.record(q.clone(), 0);
        let mut overridden = returned.clone();
        returned.advance(&obs, 2, None).unwrap();
        overridden.advance(&obs, 2, Some(1)).unwrap();
        let (p, o) = (returned.belief.probs(), overridden.belief.probs());
        assert!(p[0] > 0.8 && o[1] > 0.8, "{p:?} {o:?}");
        assert!(returned.pending.is_none());
        let mut bad = EpisodeState::new(Belief::uniform(2));
        bad.record(q, 0);
        assert!(bad.advance(&obs, 2, Some(5)).is_err());
        assert!(bad.pending.is_some(), "unchanged on error");
        assert!(bad.check(2, 3).is_err(), "pending q of the wrong size");
    }
}
