//! Per-run event logs behind `GET /v1/runs/{id}/events`.
//!
//! Every event gets the next id of its run's log; a bounded tail is kept so a follower that
//! reconnects with `Last-Event-ID` receives exactly what it missed, and a broadcast channel wakes
//! live followers. A follower too far behind for the tail gets a fresh snapshot instead.

use std::collections::VecDeque;
use std::sync::Mutex;
use tokio::sync::broadcast;

/// Events kept for resuming followers.
pub const EVENT_TAIL: usize = 512;

/// One event of a run.
#[derive(Debug, Clone)]
pub struct RunEvent {
    /// Position in the run's log, from 1.
    pub id: u64,
    /// `state` or `progress` (`snapshot` is made per follower).
    pub name: &'static str,
    /// The JSON payload.
    pub data: serde_json::Value,
    /// Whether the run has ended with this event.
    pub terminal: bool,
}

struct Log {
    last_id: u64,
    tail: VecDeque<RunEvent>,
    finished: bool,
}

/// The event log of one run.
pub struct RunEvents {
    log: Mutex<Log>,
    tx: broadcast::Sender<RunEvent>,
}

impl Default for RunEvents {
    fn default() -> Self {
        Self::new()
    }
}

/// What a follower gets when it (re)connects.
pub struct Subscription {
    /// Events to send before live ones: the missed ones on a resume, otherwise none.
    pub backlog: Vec<RunEvent>,
    /// Whether the follower must start from a snapshot (new follower, or one beyond the tail).
    pub needs_snapshot: bool,
    /// Id of the last event in the log when subscribing (the snapshot's id).
    pub last_id: u64,
    /// Whether the run had already ended.
    pub finished: bool,
    /// Live events after `last_id`.
    pub live: broadcast::Receiver<RunEvent>,
}

impl RunEvents {
    /// An empty log.
    pub fn new() -> Self {
        let (tx, _) = broadcast::channel(EVENT_TAIL);
        Self {
            log: Mutex::new(Log {
                last_id: 0,
                tail: VecDeque::with_capacity(EVENT_TAIL),
                finished: false,
            }),
            tx,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Log> {
        match self.log.lock() {
            Ok(l) => l,
            Err(p) => p.into_inner(),
        }
    }

    /// Appends an event and wakes the followers.
    pub fn publish(&self, name: &'static str, data: serde_json::Value, terminal: bool) {
        let mut log = self.lock();
        log.last_id += 1;
        let event = RunEvent {
            id: log.last_id,
            name,
            data,
            terminal,
        };
        if log.tail.len() == EVENT_TAIL {
            log.tail.pop_front();
        }
        log.tail.push_back(event.clone());
        if terminal {
            log.finished = true;
        }
        // Sent under the lock, so a subscriber sees each event either in its backlog or live,
        // never both and never neither. No receivers is fine.
        let _ = self.tx.send(event);
    }

    /// Whether the run's terminal event has been published.
    pub fn is_finished(&self) -> bool {
        self.lock().finished
    }

    /// Subscribes; `last_event_id` is the client's `Last-Event-ID`, if any.
    pub fn subscribe(&self, last_event_id: Option<u64>) -> Subscription {
        let log = self.lock();
        let live = self.tx.subscribe();
        let oldest = log.tail.front().map(|e| e.id);
        let (backlog, needs_snapshot) = match last_event_id {
            Some(seen) if seen == log.last_id => (Vec::new(), false),
            Some(seen) if seen < log.last_id && oldest.is_some_and(|o| o <= seen + 1) => (
                log.tail.iter().filter(|e| e.id > seen).cloned().collect(),
                false,
            ),
            _ => (Vec::new(), true),
        };
        Subscription {
            backlog,
            needs_snapshot,
            last_id: log.last_id,
            finished: log.finished,
            live,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resume_gets_exactly_the_missed_events() {
        let ev = RunEvents::new();
        for i in 0..5 {
            ev.publish("progress", serde_json::json!({ "done": i }), false);
        }
        let s = ev.subscribe(Some(3));
        assert!(!s.needs_snapshot);
        assert_eq!(s.backlog.iter().map(|e| e.id).collect::<Vec<_>>(), [4, 5]);
        let s = ev.subscribe(Some(5));
        assert!(s.backlog.is_empty() && !s.needs_snapshot);
        let s = ev.subscribe(None);
        assert!(s.needs_snapshot);
        assert_eq!(s.last_id, 5);
    }

    #[test]
    fn resume_beyond_the_tail_or_from_the_future_needs_a_snapshot() {
        let ev = RunEvents::new();
        for i in 0..(EVENT_TAIL + 10) {
            ev.publish("progress", serde_json::json!({ "done": i }), false);
        }
        assert!(ev.subscribe(Some(1)).needs_snapshot);
        assert!(ev.subscribe(Some(10_000)).needs_snapshot);
    }
}
