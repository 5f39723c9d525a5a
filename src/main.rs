//! The `bargein` command line. All work is in the library; `cli` only parses and prints.

mod cli;

fn main() {
    std::process::exit(cli::run());
}
