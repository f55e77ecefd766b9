//! torqued: the DFONTSM-STA sliding-mode controller of Hu et al. (2022) and its baselines, with
//! the arm model, rigid-body dynamics, trajectories and a plant simulator they run on.
//!
//! The core (`model`, `dynamics`, `kinematics`, `trajectory`, `sim`) is pure: no I/O, no async,
//! deterministic, and allocation-free per step. See ARCHITECTURE.md for how the modules depend on
//! each other.

// Index loops mirror the equations (M_ij, q_i) and read better than zipped iterators here.
#![allow(clippy::needless_range_loop)]

pub mod agent;
pub mod bus_hub;
pub mod can_bus;
pub mod canopen;
pub mod cia402;
pub mod client;
pub mod closed_loop;
pub mod control;
pub mod differentiator;
pub mod drive;
pub mod dynamics;
pub mod edge_config;
pub mod epos4;
pub mod experiment;
pub mod fractional;
pub mod handoff;
pub mod kinematics;
pub mod linalg;
pub mod math;
pub mod metrics;
pub mod model;
pub mod model_file;
pub mod proto;
pub mod reproduce;
pub mod safety;
pub mod service;
pub mod session;
pub mod sim;
pub mod sim_bus;
pub mod trajectory;
