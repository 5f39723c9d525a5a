//! Work that runs on its own thread with a deadline and a fallback: the caller never waits past
//! the deadline, whatever the server does.

use std::sync::mpsc::{self, Receiver, RecvTimeoutError, TryRecvError};
use std::time::{Duration, Instant};

/// An answer on its way. [`Pending::poll`] never blocks; [`Pending::wait`] blocks at most until
/// the deadline. Past the deadline, or when the work gives up, the fallback is the answer.
#[derive(Debug)]
pub struct Pending<T> {
    rx: Receiver<T>,
    started: Instant,
    deadline: Duration,
    fallback: T,
}

impl<T: Send + 'static> Pending<T> {
    /// Starts `work` on a new thread. `work` returning `None` means "use the fallback".
    pub fn spawn(deadline: Duration, fallback: T, work: impl FnOnce() -> Option<T> + Send + 'static) -> Pending<T> {
        let (tx, rx) = mpsc::sync_channel(1);
        let started = Instant::now();
        let spawned = std::thread::Builder::new().name("bargein-llm".into()).spawn(move || {
            if let Some(v) = work() {
                let _ = tx.send(v);
            }
        });
        // a thread that cannot start drops its sender: the fallback answers at once
        drop(spawned);
        Pending { rx, started, deadline, fallback }
    }
}

impl<T> Pending<T> {
    /// The answer if it is there, or the fallback once the work gave up or the deadline passed;
    /// `None` while still waiting. The flag is true when the work answered.
    pub fn poll(self) -> Result<(T, bool), Pending<T>> {
        match self.rx.try_recv() {
            Ok(v) => Ok((v, true)),
            Err(TryRecvError::Disconnected) => Ok((self.fallback, false)),
            Err(TryRecvError::Empty) if self.started.elapsed() >= self.deadline => Ok((self.fallback, false)),
            Err(TryRecvError::Empty) => Err(self),
        }
    }

    /// Blocks until the answer, the work giving up, or the deadline.
    pub fn wait(self) -> (T, bool) {
        let left = self.deadline.saturating_sub(self.started.elapsed());
        match self.rx.recv_timeout(left) {
            Ok(v) => (v, true),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => (self.fallback, false),
        }
    }

    /// Time until the deadline.
    pub fn time_left(&self) -> Duration {
        self.deadline.saturating_sub(self.started.elapsed())
    }

    /// The answer used when the work does not deliver.
    pub fn fallback(&self) -> &T {
        &self.fallback
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answer_fallback_and_deadline() {
        let p = Pending::spawn(Duration::from_secs(5), 0, || Some(7));
        assert_eq!(p.wait(), (7, true));
        let p = Pending::spawn(Duration::from_secs(5), 3, || None);
        assert_eq!(p.wait(), (3, false));
        let start = Instant::now();
        let p = Pending::spawn(Duration::from_millis(50), 1, || {
            std::thread::sleep(Duration::from_secs(2));
            Some(2)
        });
        let p = p.poll().expect_err("still waiting right after the start");
        assert_eq!(p.wait(), (1, false));
        let waited = start.elapsed();
        assert!(waited >= Duration::from_millis(50) && waited < Duration::from_millis(500), "{waited:?}");
    }
}
