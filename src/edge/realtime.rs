//! The operating-system side of a real-time cycle thread: SCHED_FIFO priority, `mlockall`,
//! pinning to a core ([`apply`]), and sleeps to absolute times on CLOCK_MONOTONIC
//! (`AbsoluteClock`).
//!
//! Kept apart from the cycle so the cycle reads as CAN and CiA 402 only, and so every `unsafe`
//! libc call of the agent's timing is in one place (the core pinning is [`crate::affinity`]'s,
//! shared with `--cpus`). Each setting the host refuses is a warning,
//! never an error: the agent runs on (on a laptop, in CI) and says what it could not get.

use std::time::Duration;

/// Sleeps to absolute times on CLOCK_MONOTONIC (`clock_nanosleep` with `TIMER_ABSTIME`), so
/// late wake-ups do not accumulate into drift.
pub(crate) struct AbsoluteClock {
    start: libc::timespec,
}

fn now_monotonic() -> libc::timespec {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts
}

fn ts_ns(ts: &libc::timespec) -> i128 {
    i128::from(ts.tv_sec) * 1_000_000_000 + i128::from(ts.tv_nsec)
}

impl AbsoluteClock {
    pub(crate) fn start() -> Self {
        Self {
            start: now_monotonic(),
        }
    }

    /// Sleeps until `start + offset`; returns how late it woke (zero if the time had passed
    /// and it did not sleep, then the lateness is how far past it is).
    pub(crate) fn sleep_until(&mut self, offset: Duration) -> Duration {
        let target_ns = ts_ns(&self.start) + offset.as_nanos() as i128;
        let target = libc::timespec {
            tv_sec: (target_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (target_ns % 1_000_000_000) as libc::c_long,
        };
        loop {
            // SAFETY: valid pointers; a null remainder is allowed with TIMER_ABSTIME.
            let r = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &target,
                    std::ptr::null_mut(),
                )
            };
            if r != libc::EINTR {
                break;
            }
        }
        let late = ts_ns(&now_monotonic()) - target_ns;
        Duration::from_nanos(late.max(0) as u64)
    }
}

/// Applies the real-time settings to the calling thread; returns a warning per setting the
/// host refused (the agent runs on, and says so).
pub fn apply(rt: &crate::edge::config::Realtime) -> Vec<String> {
    let mut warnings = Vec::new();
    let errno = || std::io::Error::last_os_error().to_string();
    if rt.lock_memory {
        // SAFETY: plain syscall with flags.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            warnings.push(format!(
                "mlockall refused ({}): page faults may delay cycles; give the agent \
                 CAP_IPC_LOCK or a memlock ulimit",
                errno()
            ));
        }
    }
    if let Some(cpu) = rt.cpu_core {
        if let Err(e) = crate::affinity::pin_current_thread(&[cpu]) {
            warnings.push(format!("pinning the cycle to core {cpu} refused ({e})"));
        }
    }
    if rt.priority > 0 {
        let param = libc::sched_param {
            sched_priority: i32::from(rt.priority),
        };
        // SAFETY: a valid sched_param for the calling thread (pid 0).
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            warnings.push(format!(
                "SCHED_FIFO priority {} refused ({}): the cycle runs under the normal \
                 scheduler; give the agent CAP_SYS_NICE or an rtprio ulimit",
                rt.priority,
                errno()
            ));
        }
    }
    warnings
}
