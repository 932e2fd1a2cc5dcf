//! What only CPU adapters (Mesa's lavapipe, llvmpipe underneath) need: the driver's compute
//! threads pinned one per CPU when a device opens ([`threads`]), and the vector width the CLI
//! asks llvmpipe for before it loads ([`vectors`]). GPUs never reach this module's effects.

pub mod threads;
pub mod vectors;
