//! One run's machinery: the trainer and its sinks, the drivers of `fql train`, evaluation, checkpoints, the
//! run directory and its logs, the progress display, and a run's logs in the viewer. Grids of runs, Slurm and
//! the results report are `experiments`'; the served policy is `agent::online_agent`.

pub mod checkpoint;
pub mod config_file;
pub mod drive;
pub mod evaluate;
pub mod interrupt;
pub mod offline;
pub mod progress;
pub mod run_dir;
pub mod trainer;
pub mod training;
pub mod view;
