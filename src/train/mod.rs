//! Driving a learner over a task: the online agent, the trainer and its sinks, the drivers of `fql train`,
//! evaluation, checkpoints, the run directory, grids, the results report and a run's logs in the viewer.

pub mod checkpoint;
pub mod config_file;
pub mod drive;
pub mod evaluate;
pub mod grid;
pub mod interrupt;
pub mod offline;
pub mod online_agent;
pub mod progress;
pub mod report;
pub mod run_dir;
pub mod slurm;
pub mod trainer;
pub mod training;
pub mod view;
