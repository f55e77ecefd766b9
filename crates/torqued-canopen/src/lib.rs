//! torqued's drive layer, sans-IO: the CANopen (CiA 301) master protocol ([`canopen`]: frames,
//! NMT, heartbeat, EMCY, SDO, PDO, the slcan codec, bus load), the CiA 402 power state machine
//! ([`cia402`]), the Maxon EPOS4 specifics — objects, units, the CST exchange and a simulated
//! drive ([`epos4`]) — and one drive's bring-up as a state machine ([`drive`]).
//!
//! Nothing here does I/O or knows about threads or async: every function takes frames and an
//! injected time and returns frames, so all of it is tested without a bus. The transports
//! (slcan over TCP or serial, SocketCAN, the in-process simulated bus) live with the edge agent
//! in `torqued::edge::bus`. [`canopen`] knows no particular drive; [`epos4`] builds on it.

// No unwrap() in library code (CODE_STYLE.md): a value that cannot be absent says why with
// expect(), everything else is an error the caller handles.
#![cfg_attr(not(test), deny(clippy::unwrap_used))]

pub mod canopen;
pub mod cia402;
pub mod drive;
pub mod epos4;
