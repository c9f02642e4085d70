//! `r3dcgi devices`: the USB and serial devices the drivers can use.

use clap::Args;
use std::process::ExitCode;

/// `r3dcgi devices`.
#[derive(Args)]
pub struct DevicesArgs {
    /// Print a JSON array instead of text.
    #[arg(long)]
    json: bool,
}

/// Lists the devices found, and why one cannot be opened.
pub fn run(args: DevicesArgs) -> ExitCode {
    let json = args.json;
    let found = r3dcgi_drivers::discovery::list_devices();
    if json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&found).unwrap_or_default()
        );
    } else if found.is_empty() {
        outln!("no D4100 on USB and no serial port found");
    } else {
        for d in &found {
            let ids = match (d.vid, d.pid) {
                (Some(v), Some(p)) => format!(" {v:04x}:{p:04x}"),
                _ => String::new(),
            };
            let state = match &d.reason {
                None => "usable".to_owned(),
                Some(r) => format!("not usable: {r}"),
            };
            outln!(
                "{} {}{} {} ({})",
                d.bus,
                d.location,
                ids,
                d.description.as_deref().unwrap_or(""),
                state
            );
        }
    }
    ExitCode::SUCCESS
}
