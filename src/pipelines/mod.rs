//! Pipelines over the models: latent decoding and trajectory generation, scoring, the policy.

pub mod generate;
pub mod imitate;
pub mod policy;
pub mod score;
