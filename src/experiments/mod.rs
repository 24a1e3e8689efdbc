//! Experiments over many runs: grids of runs and their exported logs (`fql bench learn`), a grid as a Slurm
//! job array, the results report and its plots (`fql report`), and the in-process benchmarks (`fql bench
//! kernels`, `learner`, `env`, …) the unsure scores' study (`fql bench unsure`) and its tables (`fql report --unsure`). Each run itself is `train`'s; `fql bench ros` is `nodes::bench`, as it
//! needs DDS.

pub mod bench;
pub mod grid;
pub mod report;
pub mod slurm;
pub mod unsure_report;
pub mod unsure_study;
