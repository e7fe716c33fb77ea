//! Ending a process cleanly on SIGINT (Ctrl-C) or SIGTERM: the first signal asks the run to stop
//! (a final tick, a summary, a closed recording), a second one exits at once.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Resolves on the next SIGINT or (on Unix) SIGTERM.
pub async fn signalled() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Sets `stop` on the first signal; exits with status 130 on the second. Call inside a runtime.
pub fn stop_on_signal(stop: Arc<AtomicBool>) {
    tokio::spawn(async move {
        signalled().await;
        tracing::info!("stopping (a second signal exits at once)");
        stop.store(true, Ordering::SeqCst);
        signalled().await;
        std::process::exit(130);
    });
}
