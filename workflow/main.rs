//! The `subretinal` command-line tool: parses the command line and runs it (`subretinal::cli`).

use subretinal::cli::exit_status::ExitStatus;

/// Counts each thread's allocations, so benchmarks and runs can show the control loop makes none.
#[global_allocator]
static ALLOCATOR: subretinal::alloc_count::CountingAllocator = subretinal::alloc_count::CountingAllocator;

fn main() {
    let status = match subretinal::cli::dispatch(subretinal::cli::args::parse()) {
        Ok(status) => status,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitStatus::of_error(&e)
        }
    };
    std::process::exit(status.code());
}
