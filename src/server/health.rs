//! What makes the server unhealthy: an engine that stopped stepping after a failure, an
//! accepted edit the engine could not apply, or a journal that refuses appends. `GET
//! /healthz` answers 503 with these reasons while any holds, so that an orchestrator takes
//! the server out of service and a person reads why. (An engine an operator paused with the
//! `settings` message is not a failure: it answers 200, with `paused` in the body.)

use std::sync::Mutex;

#[derive(Default)]
pub struct Health {
    engine: Mutex<Option<String>>,
    journal: Mutex<Option<String>>,
    /// An accepted edit the engine could not apply: the lightmap no longer follows the
    /// journal until a restart replays it. Never cleared.
    diverged: Mutex<Option<String>>,
}

impl Health {
    /// The engine failed and its updates are paused; `None` once it steps again.
    pub fn set_engine_failure(&self, why: Option<String>) {
        *self.engine.lock().unwrap() = why;
    }

    /// The journal refused an append; `None` once one succeeds.
    pub fn set_journal_failure(&self, why: Option<String>) {
        *self.journal.lock().unwrap() = why;
    }

    /// An accepted edit failed to apply.
    pub fn set_diverged(&self, why: String) {
        *self.diverged.lock().unwrap() = Some(why);
    }

    /// Why the server is unhealthy; empty when it is healthy.
    pub fn reasons(&self) -> Vec<String> {
        let engine = self.engine.lock().unwrap().clone();
        let journal = self.journal.lock().unwrap().clone();
        let diverged = self.diverged.lock().unwrap().clone();
        engine
            .map(|e| format!("engine failed, updates paused: {e}"))
            .into_iter()
            .chain(journal.map(|j| format!("journal refuses edits: {j}")))
            .chain(diverged.map(|d| {
                format!("an accepted edit failed to apply ({d}); restart to replay the journal")
            }))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reasons_hold_until_cleared() {
        let h = Health::default();
        assert!(h.reasons().is_empty());
        h.set_engine_failure(Some("device lost".into()));
        h.set_journal_failure(Some("disk full".into()));
        let r = h.reasons();
        assert_eq!(r.len(), 2);
        assert!(r[0].contains("device lost") && r[1].contains("disk full"));
        h.set_engine_failure(None);
        assert_eq!(h.reasons().len(), 1);
        h.set_journal_failure(None);
        assert!(h.reasons().is_empty());
        h.set_diverged("unknown object 3".into());
        h.set_engine_failure(None);
        assert!(h.reasons()[0].contains("unknown object 3"));
    }
}
