//! The launcher's library: the in-process reference loop (ground truth), the QP export, and
//! the whole fleet on Zenoh ([`launcher`]).

pub mod bench;
pub mod launcher;
pub mod orca;
pub mod plot;
pub mod reference;

pub use simulator::trace_csv;
