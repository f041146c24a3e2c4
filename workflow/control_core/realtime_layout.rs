//! Where the threads of `run --realtime` run on a small machine (SPEC §4, §13). The last CPU the
//! process may use is the real-time core: the control thread (SCHED_FIFO 80), the watchdog above
//! it (85) and the device adapters' I/O workers below it (70) are pinned there. Every other CPU
//! is the background: the perception worker (which renders the simulated OCT volumes and
//! localizes the needle) is pinned there at SCHED_BATCH. The recorder's writer and anything else
//! at normal priority may run on either core, but never ahead of a SCHED_FIFO thread. Memory is locked (`mlockall`) and the control thread's
//! stack prefaulted before the loop starts, so no page fault stalls a cycle.
//!
//! What the OS refuses (no CAP_SYS_NICE, no CAP_IPC_LOCK, a single CPU) is reported at start
//! with what it means; the run goes on, and SR-TIMING still trips on any stall past its budget.

use serde::Serialize;
use std::sync::OnceLock;

/// SCHED_FIFO priorities: the watchdog preempts the loop, the loop its device adapters.
pub const WATCHDOG_PRIORITY: i32 = 85;
pub const CONTROL_PRIORITY: i32 = 80;
pub const IO_PRIORITY: i32 = 70;
/// Stack the control thread touches before its loop (std threads get 2 MiB).
const PREFAULT_STACK: usize = 512 * 1024;

/// The CPUs of the layout.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CpuPlan {
    pub cpus: Vec<usize>,
    pub realtime_cpu: usize,
    pub background_cpus: Vec<usize>,
}

/// What the OS granted, for the start-up report and `summary.json`.
#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct LayoutReport {
    pub cpus: Vec<usize>,
    pub realtime_cpu: Option<usize>,
    pub background_cpus: Vec<usize>,
    pub memory_locked: bool,
    pub control_fifo: bool,
    pub control_pinned: bool,
    pub prefaulted_stack_kib: usize,
    /// What is missing and what it means, one line each.
    pub warnings: Vec<String>,
}

static PLAN: OnceLock<CpuPlan> = OnceLock::new();

/// The CPUs this process may run on.
fn allowed_cpus() -> Vec<usize> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: a zeroed cpu_set_t is valid; sched_getaffinity fills it for this thread.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) == 0 {
                return (0..libc::CPU_SETSIZE as usize).filter(|&c| libc::CPU_ISSET(c, &set)).collect();
            }
        }
    }
    vec![0]
}

/// The layout for this machine, computed once (before any thread is moved).
pub fn plan() -> &'static CpuPlan {
    PLAN.get_or_init(|| {
        let cpus = allowed_cpus();
        let realtime_cpu = cpus.last().copied().unwrap_or(0);
        let mut background_cpus: Vec<usize> = cpus.iter().copied().filter(|&c| c != realtime_cpu).collect();
        if background_cpus.is_empty() {
            background_cpus.push(realtime_cpu);
        }
        CpuPlan { cpus, realtime_cpu, background_cpus }
    })
}

/// Pin the calling thread to `cpus`; false when refused.
pub fn pin_current_thread(cpus: &[usize]) -> bool {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: a zeroed cpu_set_t is valid; CPU_SET stays inside it for cpu < CPU_SETSIZE.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for &c in cpus.iter().filter(|&&c| c < libc::CPU_SETSIZE as usize) {
                libc::CPU_SET(c, &mut set);
            }
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = cpus;
        false
    }
}

/// Lock every page the process has mapped now (code, data, the heap and stacks so far) in
/// memory; false when refused. Not `MCL_FUTURE`: then every later mapping is populated when it
/// is made, under the address-space lock, and the perception worker's volume buffers (tens of
/// MB each) stalled the control thread for 100 ms at a time (measured). The loop allocates
/// nothing, so what it touches is mapped before it starts.
pub fn lock_memory() -> bool {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain syscall with valid flags.
        unsafe { libc::mlockall(libc::MCL_CURRENT) == 0 }
    }
    #[cfg(not(target_os = "linux"))]
    false
}

/// Touch `bytes` of the calling thread's stack so that its pages are resident before the loop.
#[inline(never)]
fn prefault_stack(bytes: usize) -> usize {
    const CHUNK: usize = 64 * 1024;
    fn touch(left: usize) -> usize {
        let mut page = [0u8; CHUNK];
        std::hint::black_box(&mut page);
        if left > CHUNK {
            CHUNK + touch(left - CHUNK)
        } else {
            CHUNK
        }
    }
    touch(bytes)
}

/// The control thread: locks memory, pins itself to the real-time core at SCHED_FIFO and
/// prefaults its stack. Returns the report, with a warning for each thing refused.
pub fn enter_control() -> LayoutReport {
    let plan = plan();
    let memory_locked = lock_memory();
    let control_pinned = pin_current_thread(&[plan.realtime_cpu]);
    let control_fifo = crate::control_core::realtime::try_sched_fifo(CONTROL_PRIORITY);
    let prefaulted = prefault_stack(PREFAULT_STACK);
    let mut warnings = Vec::new();
    if !control_fifo {
        warnings.push(
            "SCHED_FIFO refused (needs CAP_SYS_NICE or RLIMIT_RTPRIO): the loop, the watchdog and the adapters run at normal priority, so a busy machine can delay them past the SR-TIMING deadlines and end the procedure safely".to_string(),
        );
    }
    if plan.cpus.len() < 2 {
        warnings.push(
            "one CPU: perception shares the control core; the loop preempts them (SCHED_FIFO), so perception gets only what is left and can miss its deadline"
                .to_string(),
        );
    }
    if !control_pinned {
        warnings.push("CPU affinity refused: the real-time threads may share a core with anything".to_string());
    }
    if !memory_locked {
        warnings.push("mlockall refused (needs CAP_IPC_LOCK or RLIMIT_MEMLOCK): a page fault can stall a cycle".to_string());
    }
    LayoutReport {
        cpus: plan.cpus.clone(),
        realtime_cpu: Some(plan.realtime_cpu),
        background_cpus: plan.background_cpus.clone(),
        memory_locked,
        control_fifo,
        control_pinned,
        prefaulted_stack_kib: prefaulted / 1024,
        warnings,
    }
}

/// The watchdog thread: the real-time core, SCHED_FIFO above the control loop.
pub fn enter_watchdog() {
    pin_current_thread(&[plan().realtime_cpu]);
    let _ = crate::control_core::realtime::try_sched_fifo(WATCHDOG_PRIORITY);
}

/// A device adapter's I/O worker: the real-time core, SCHED_FIFO below the control loop (it must
/// answer a state request within the period, and a loop that preempts it only waits for it).
pub fn enter_io() {
    pin_current_thread(&[plan().realtime_cpu]);
    let _ = crate::control_core::realtime::try_sched_fifo(IO_PRIORITY);
}

/// Perception (OCT rendering and localization): the background CPUs at SCHED_BATCH, a CPU-bound
/// class that never preempts anything on wake-up and can never take a real-time thread's CPU.
pub fn enter_background() {
    pin_current_thread(&plan().background_cpus);
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: plain syscall on the calling thread with a valid parameter struct.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_BATCH, &param) } != 0 {
            crate::control_core::realtime::set_normal_scheduling();
        }
    }
}

impl LayoutReport {
    /// One line for the start of a run.
    pub fn describe(&self) -> String {
        let granted = |ok: bool| if ok { "granted" } else { "REFUSED" };
        format!(
            "real time: CPUs {:?}; control (SCHED_FIFO {CONTROL_PRIORITY}: {}), watchdog ({WATCHDOG_PRIORITY}) and device adapters ({IO_PRIORITY}) pinned to CPU {} ({}); perception (SCHED_BATCH) on CPUs {:?}; mlockall {}; {} KiB of stack prefaulted",
            self.cpus,
            granted(self.control_fifo),
            self.realtime_cpu.unwrap_or(0),
            granted(self.control_pinned),
            self.background_cpus,
            granted(self.memory_locked),
            self.prefaulted_stack_kib
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_keeps_a_core_for_the_loop_when_there_are_two() {
        let plan = plan();
        assert!(plan.cpus.contains(&plan.realtime_cpu));
        if plan.cpus.len() > 1 {
            assert!(!plan.background_cpus.contains(&plan.realtime_cpu));
            assert_eq!(plan.background_cpus.len() + 1, plan.cpus.len());
        } else {
            assert_eq!(plan.background_cpus, vec![plan.realtime_cpu]);
        }
    }
}
