//! Ending a process cleanly on SIGINT (Ctrl-C) or SIGTERM: the first signal asks the run to stop
//! (a final tick, a summary, a closed recording), a second one exits at once.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The signals that end a run, registered when this is created: one that arrives before anyone
/// waits on it (during start-up, before the waiting task first runs) is kept, not lost.
pub struct Signals {
    #[cfg(unix)]
    interrupt: tokio::signal::unix::Signal,
    #[cfg(unix)]
    terminate: tokio::signal::unix::Signal,
}

impl Signals {
    /// Registers the handlers; call inside a Tokio runtime.
    pub fn new() -> std::io::Result<Self> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{signal, SignalKind};
            Ok(Signals {
                interrupt: signal(SignalKind::interrupt())?,
                terminate: signal(SignalKind::terminate())?,
            })
        }
        #[cfg(not(unix))]
        Ok(Signals {})
    }

    /// Resolves on the next SIGINT or SIGTERM.
    pub async fn next(&mut self) {
        #[cfg(unix)]
        tokio::select! {
            _ = self.interrupt.recv() => {}
            _ = self.terminate.recv() => {}
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Sets `stop` on the first signal; exits with status 130 on the second. The handlers are in
/// place when this returns. Call inside a Tokio runtime.
pub fn stop_on_signal(stop: Arc<AtomicBool>) {
    let mut signals = match Signals::new() {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!("no signal handling: {e}");
            return;
        }
    };
    tokio::spawn(async move {
        signals.next().await;
        tracing::info!("stopping (a second signal exits at once)");
        stop.store(true, Ordering::SeqCst);
        signals.next().await;
        std::process::exit(130);
    });
}
