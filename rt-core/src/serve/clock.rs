//! The monotonic clock, absolute-deadline sleeping, real-time scheduling for the loop thread, and a
//! raised share of the CPU for the threads that carry heartbeats.

/// Nanoseconds on CLOCK_MONOTONIC.
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid timespec to write into; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until the absolute CLOCK_MONOTONIC time `deadline_ns` (no drift: the deadline, not the
/// duration, is what the kernel sees). Returns at once if it has passed.
#[inline]
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc =
            unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Asks for SCHED_FIFO at `priority` for the calling thread and locks the process's memory. Returns a
/// warning for each that the process is not allowed to do; neither is fatal.
pub fn try_realtime(priority: i32) -> Vec<String> {
    let mut warnings = Vec::new();
    let param = libc::sched_param { sched_priority: priority };
    // SAFETY: plain syscalls on the calling thread / process with valid arguments.
    unsafe {
        if libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) != 0 {
            warnings.push(format!(
                "SCHED_FIFO priority {priority} not allowed (needs CAP_SYS_NICE or an rtprio limit); running with normal scheduling"
            ));
        }
        if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) != 0 {
            warnings.push("mlockall not allowed (needs CAP_IPC_LOCK or a memlock limit); memory may page".into());
        }
    }
    warnings
}

/// The nice value of the threads that carry heartbeats and commands to the loop (a core's
/// connection readers and hub, a server's bridge to its core): on a host loaded with other work
/// they are scheduled ahead of it, so a busy machine does not starve the watchdog's heartbeats
/// into a false trip. They do little work, so they take little from anyone.
pub const HEARTBEAT_PATH_NICE: i32 = -10;

/// Gives the calling thread [`HEARTBEAT_PATH_NICE`]. Returns whether that was allowed (it needs
/// CAP_SYS_NICE, as SCHED_FIFO does; without it the thread keeps the normal share, as before).
pub fn favour_heartbeat_thread() -> bool {
    // SAFETY: gettid has no preconditions; setpriority on the calling thread's own id.
    unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, HEARTBEAT_PATH_NICE) == 0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn own_nice() -> i32 {
        // SAFETY: gettid has no preconditions; getpriority of the calling thread's own id.
        unsafe { libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t) }
    }

    #[test]
    fn a_favoured_thread_has_the_heartbeat_paths_nice_value_when_allowed() {
        let before = own_nice();
        let (allowed, nice) = std::thread::spawn(|| (favour_heartbeat_thread(), own_nice())).join().unwrap();
        if allowed {
            assert_eq!(nice, HEARTBEAT_PATH_NICE);
        } else {
            assert_eq!(nice, before, "refused: the thread keeps its share");
        }
        assert_eq!(own_nice(), before, "only the favoured thread changes");
    }
}
