//! torqued's control core: the DFONTSM-STA sliding-mode controller of Hu et al. (2022) and its
//! baselines (FONTSM, FONTSM-STA), the arm model and rigid-body dynamics they run on, reference
//! trajectories, a plant simulator, the paper's figures of merit, the transport-free controller
//! session and the edge agent's safety supervisor.
//!
//! Everything here is pure: no I/O (the model file loader takes text), no async, no threads,
//! deterministic, and allocation-free per control step. The crate's manifest is the proof: it
//! depends on nalgebra, serde, toml and thiserror only, so nothing here can reach the network,
//! a database or a CAN bus. The server (`torqued::server`), the edge agent (`torqued::edge`) and
//! the experiment queue (`torqued::experiment`) wrap it.
//!
//! Modules, from the bottom up:
//! - [`model`] (and [`model_file`]): the arm; [`linalg`] fixed-capacity joint vectors;
//!   [`math`] sign and sig(x)^p.
//! - [`dynamics`] (`rnea`, `crba`, gravity, forward dynamics) and [`kinematics`].
//! - [`trajectory`]: references, the benchmark cases, and the blend that joins two of them.
//! - [`differentiator`] (Levant) and [`fractional`] (Grünwald–Letnikov) operators.
//! - [`control`]: the three controllers behind one `Controller`, and their gains.
//! - [`sim`], [`closed_loop`], [`figures`], [`reproduce`]: the simulated arm, a controller
//!   against it, the paper's metrics, the paper's comparison.
//! - [`sweep`]: the controllers over a grid of one or two parameters (robustness maps).
//! - [`tuning`]: the search space and objective of `torqued tune` (the optimiser is outside).
//! - [`session`]: one controller session without its transport; [`safety`]: the edge agent's
//!   per-cycle envelope.

// No unwrap() in library code (CODE_STYLE.md): a value that cannot be absent says why with
// expect(), everything else is an error the caller handles.
#![cfg_attr(not(test), deny(clippy::unwrap_used))]
// Index loops mirror the equations (M_ij, q_i) and read better than zipped iterators here.
#![allow(clippy::needless_range_loop)]

pub mod closed_loop;
pub mod control;
pub mod differentiator;
pub mod dynamics;
pub mod figures;
pub mod fractional;
pub mod kinematics;
pub mod linalg;
pub mod math;
pub mod model;
pub mod model_file;
pub mod reproduce;
pub mod safety;
pub mod session;
pub mod sim;
pub mod sweep;
pub mod trajectory;
pub mod tuning;
