//! `r3dcgi ptu`: PicoQuant PTU (TTTR) files.

use super::exit::library_error;
use clap::Subcommand;
use std::path::PathBuf;
use std::process::ExitCode;

/// `r3dcgi ptu` subcommands.
#[derive(Subcommand)]
pub enum PtuCommand {
    /// Record type, resolutions, photons per channel, overflows, markers and the last time.
    Info {
        /// The PTU file.
        file: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Split a T3 stream at each pattern marker and histogram every segment (histograms.npy).
    Histograms {
        /// The PTU file.
        file: PathBuf,
        /// Marker bitmask that starts a pattern, as stored (e.g. 4).
        #[arg(long)]
        marker: u8,
        /// Bin width, ps.
        #[arg(long)]
        bin_width_ps: u64,
        /// Bins per histogram.
        #[arg(long)]
        bins: usize,
        /// Micro time of the first bin's left edge, ps.
        #[arg(long, default_value_t = 0)]
        offset_ps: i64,
        /// Folder to write histograms.npy into.
        #[arg(long)]
        out: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Runs one `r3dcgi ptu` subcommand.
pub fn run(command: PtuCommand) -> ExitCode {
    match command {
        PtuCommand::Info { file, json } => match r3dcgi::ptu::info(&file) {
            Ok(summary) => {
                if json {
                    outln!(
                        "{}",
                        serde_json::to_string_pretty(&summary).unwrap_or_default()
                    );
                } else {
                    let c = &summary.counts;
                    outln!(
                        "record type          {} (0x{:08x})",
                        summary.record_type,
                        summary.record_type_code
                    );
                    outln!(
                        "resolution           {:?} s (global {:?} s)",
                        summary.resolution_s,
                        summary.global_resolution_s
                    );
                    outln!("records              {}", c.records);
                    for (ch, n) in &c.photons_per_channel {
                        outln!("photons channel {ch:<4} {n}");
                    }
                    outln!(
                        "overflow records     {} ({} overflows)",
                        c.overflow_records,
                        c.overflows
                    );
                    for (mask, n) in &c.markers_per_mask {
                        outln!("markers mask {mask:<7} {n}");
                    }
                    outln!("last photon          {:?}", c.last_photon_time);
                }
                ExitCode::SUCCESS
            }
            Err(e) => library_error(&e),
        },
        PtuCommand::Histograms {
            file,
            marker,
            bin_width_ps,
            bins,
            offset_ps,
            out,
            json,
        } => match r3dcgi::ptu::histograms(&file, marker, bin_width_ps, bins, offset_ps, &out) {
            Ok(report) => {
                if json {
                    outln!(
                        "{}",
                        serde_json::to_string_pretty(&report).unwrap_or_default()
                    );
                } else {
                    outln!(
                        "{} patterns x {} bins into {}; {} photons binned, {} before the first marker, {} outside the window",
                        report.patterns,
                        report.bins,
                        out.join("histograms.npy").display(),
                        report.photons_binned,
                        report.dropped_before_first_marker,
                        report.dropped_outside_window
                    );
                }
                ExitCode::SUCCESS
            }
            Err(e) => library_error(&e),
        },
    }
}
