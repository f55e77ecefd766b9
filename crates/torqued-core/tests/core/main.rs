//! The control core from outside, with nothing but the core: rigid-body dynamics against
//! physical invariants and Pinocchio's golden values, the fractional operators against analytic
//! results, the simulator (energy, symmetry, sensors, mismatch) and the sweeps over it.
//!
//! One binary (each file of this folder is a module): `cargo test -p torqued-core` builds it
//! without tonic, SQLite or the CAN code.

mod dynamics_invariants;
mod fractional;
mod geared;
mod simulator;
mod sweep;
