//! The `subretinal` command-line tool: parses the command line and runs it (`subretinal::cli`).

use subretinal::cli::exit_status::ExitStatus;

/// Counts each thread's allocations, so benchmarks and runs can show the control loop makes none.
#[global_allocator]
static ALLOCATOR: subretinal::alloc_count::CountingAllocator = subretinal::alloc_count::CountingAllocator;

fn main() {
    // candle sizes its thread pool from RAYON_NUM_THREADS and, when it is unset, re-reads
    // /proc/cpuinfo on every matrix product (a tenth of the detector's time). Set once here,
    // before any thread exists.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    }
    let status = match subretinal::cli::dispatch(subretinal::cli::args::parse()) {
        Ok(status) => status,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitStatus::of_error(&e)
        }
    };
    std::process::exit(status.code());
}
