//! The learners, pure computation and no I/O: FQL (docs/algorithm.md §1–§5: [`fql`], its contrastive VAE
//! [`cvae`], the orthonormal background [`orthonormal`], [`action_scale`]) and the baselines ([`td3`] for TD3
//! and DDPG, [`sac`]), the losses they share with their backwards ([`losses`]), the typed config
//! ([`config`]), the replay buffer, what every learner checkpoints ([`params`]), and the served policy that
//! turns environment steps into transitions ([`online_agent`]) with its unsure scores ([`unsure`]). The arithmetic is [`crate::nn`]'s. The
//! trainer and the ROS agent node both drive a [`Learner`].

pub mod action_scale;
pub mod config;
pub mod cvae;
pub mod fql;
pub mod learner;
pub mod losses;
pub mod online_agent;
pub mod orthonormal;
pub mod params;
pub mod profile;
pub mod replay_buffer;
pub mod sac;
pub mod td3;
pub mod unsure;

pub use learner::{ActOutput, Algo, Learner, Losses};
pub use params::RngState;

use candle_core::Result;

/// Builds a freshly initialised learner for a config and task sizes.
pub fn build_learner(algo: Algo, config: &config::Config, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Box<dyn Learner>> {
    let common = config.common_for(algo);
    Ok(match algo {
        Algo::Fql => Box::new(fql::Fql::new(common, config.fql.clone(), obs_dim, act_dim, seed)?),
        Algo::Td3 => Box::new(td3::Td3::new(common, config.td3.clone(), obs_dim, act_dim, seed)?),
        Algo::Ddpg => Box::new(td3::Td3::new(common, config.ddpg.clone(), obs_dim, act_dim, seed)?),
        Algo::Sac => Box::new(sac::Sac::new(common, config.sac.clone(), obs_dim, act_dim, seed)?),
    })
}
