//! Background tasks that end with the node that spawned them.

use tokio::task::JoinHandle;

/// Spawned tasks (queryables, intake loops), aborted when this is dropped: every way out of a
/// node's run function, an early `?` included, stops them.
#[derive(Default)]
pub struct Tasks(Vec<JoinHandle<()>>);

impl Tasks {
    pub fn new() -> Self {
        Tasks::default()
    }

    pub fn push(&mut self, task: JoinHandle<()>) {
        self.0.push(task);
    }
}

impl Extend<JoinHandle<()>> for Tasks {
    fn extend<I: IntoIterator<Item = JoinHandle<()>>>(&mut self, iter: I) {
        self.0.extend(iter);
    }
}

impl Drop for Tasks {
    fn drop(&mut self) {
        for t in &self.0 {
            t.abort();
        }
    }
}
