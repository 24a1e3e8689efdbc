//! Driving a learner over a task: the online agent, the in-process training loop, evaluation, checkpoints and
//! the results report.

pub mod agent;
pub mod checkpoint;
pub mod evaluate;
pub mod grid;
pub mod offline;
pub mod progress;
pub mod report;
pub mod run;
