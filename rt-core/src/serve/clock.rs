//! The monotonic clock, absolute-deadline sleeping and real-time scheduling for the loop thread.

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
