//! CPU affinity: the cores a thread may run on (`sched_setaffinity`).
//!
//! A thread passes its set on to every thread it spawns, so [`pin_current_thread`] on `main`
//! before any runtime starts pins the whole process: `torqued serve --cpus` and `torqued edge
//! run --cpus` do that. Why a co-located server and agent want one core between them: on a VM a
//! wake-up that crosses cores costs several µs each way, and a state → torque round trip has
//! two (README, *Measured: the client and the server on one core*).

/// Why the cores could not be set.
#[derive(Debug, thiserror::Error)]
pub enum AffinityError {
    #[error("no core given")]
    Empty,
    #[error("core {core} is past the largest a CPU set can name ({max})")]
    OutOfRange { core: usize, max: usize },
    /// The kernel's EINVAL: none of the cores is online or allowed to this process (a
    /// container's `cpuset`, say).
    #[error("the host refused cores {cores:?}")]
    Refused {
        cores: Vec<usize>,
        source: std::io::Error,
    },
    /// `sched_getaffinity` failed: the thread's present cores could not be read.
    #[error("reading the cores this thread may run on")]
    Query(#[source] std::io::Error),
    /// Some of the cores are not there: the kernel keeps the ones it has and drops the rest
    /// silently, so this is checked after the call (and the thread's set restored).
    #[error("cores {missing:?} are not online or not allowed to this process")]
    Unavailable { missing: Vec<usize> },
}

/// Largest core index a `cpu_set_t` can hold, plus one.
const SET_SIZE: usize = libc::CPU_SETSIZE as usize;

/// Restricts the calling thread (and the threads it spawns from now on) to `cores`: all of
/// them or, on an error, none (the thread keeps the cores it had).
pub fn pin_current_thread(cores: &[usize]) -> Result<(), AffinityError> {
    let before = current_thread_cores().map_err(AffinityError::Query)?;
    set_cores(cores)?;
    let now = current_thread_cores().map_err(AffinityError::Query)?;
    let mut missing: Vec<usize> = cores.iter().copied().filter(|c| !now.contains(c)).collect();
    if missing.is_empty() {
        return Ok(());
    }
    missing.sort_unstable();
    missing.dedup();
    // `before` is a set the kernel gave this thread, so it takes it back.
    set_cores(&before)?;
    Err(AffinityError::Unavailable { missing })
}

/// One `sched_setaffinity` call for the calling thread.
fn set_cores(cores: &[usize]) -> Result<(), AffinityError> {
    if cores.is_empty() {
        return Err(AffinityError::Empty);
    }
    if let Some(&core) = cores.iter().find(|&&c| c >= SET_SIZE) {
        return Err(AffinityError::OutOfRange {
            core,
            max: SET_SIZE - 1,
        });
    }
    // SAFETY: a zeroed cpu_set_t is the empty set; every index was checked < CPU_SETSIZE above;
    // pid 0 is the calling thread and the size is the set's own.
    let r = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cores {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if r == 0 {
        Ok(())
    } else {
        Err(AffinityError::Refused {
            cores: cores.to_vec(),
            source: std::io::Error::last_os_error(),
        })
    }
}

/// The cores the calling thread may run on now, ascending.
pub fn current_thread_cores() -> std::io::Result<Vec<usize>> {
    // SAFETY: a zeroed cpu_set_t is a valid out-buffer of the size passed; CPU_ISSET reads
    // indices < CPU_SETSIZE only.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok((0..SET_SIZE)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pinned_thread_and_the_threads_it_spawns_run_on_that_core_only() {
        // In a thread of its own, so the test harness's other threads keep their cores.
        std::thread::spawn(|| {
            let allowed = current_thread_cores().unwrap();
            let core = *allowed.last().unwrap();
            pin_current_thread(&[core]).unwrap();
            assert_eq!(current_thread_cores().unwrap(), vec![core]);
            let child = std::thread::spawn(|| current_thread_cores().unwrap());
            assert_eq!(child.join().unwrap(), vec![core]);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn bad_core_lists_are_refused_and_change_nothing() {
        std::thread::spawn(|| {
            let before = current_thread_cores().unwrap();
            assert!(matches!(pin_current_thread(&[]), Err(AffinityError::Empty)));
            let err = pin_current_thread(&[0, SET_SIZE]).unwrap_err();
            assert!(
                matches!(err, AffinityError::OutOfRange { core, .. } if core == SET_SIZE),
                "{err}"
            );
            // The last index a set can name: no machine this runs on has that many cores.
            let err = pin_current_thread(&[SET_SIZE - 1]).unwrap_err();
            assert!(matches!(err, AffinityError::Refused { .. }), "{err}");
            assert_eq!(current_thread_cores().unwrap(), before);
            // With a core it has, the kernel would keep that one and drop the other silently.
            let err = pin_current_thread(&[before[0], SET_SIZE - 1]).unwrap_err();
            assert!(
                matches!(&err, AffinityError::Unavailable { missing } if *missing == [SET_SIZE - 1]),
                "{err}"
            );
            assert_eq!(current_thread_cores().unwrap(), before);
        })
        .join()
        .unwrap();
    }
}
