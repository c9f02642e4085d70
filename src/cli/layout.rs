//! `r3dcgi layout`: a sampling layout's facts and its cell map.

use super::args::LayoutArgs;
use super::exit::usage_error;
use clap::Args;
use r3dcgi::imaging::layout::DEFAULT_CARTESIAN_RADIUS_MM;
use std::path::PathBuf;
use std::process::ExitCode;

/// `r3dcgi layout`.
#[derive(Args)]
pub struct LayoutCommand {
    #[command(flatten)]
    layout: LayoutArgs,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Draw the cell map into this PNG file.
    #[arg(long)]
    png: Option<PathBuf>,
}

/// Prints the layout's facts (text or JSON) and draws its cell map if asked.
pub fn run(args: LayoutCommand) -> ExitCode {
    let LayoutCommand { layout, json, png } = args;
    let spec = match layout.spec(DEFAULT_CARTESIAN_RADIUS_MM) {
        Ok(s) => s,
        Err(e) => return usage_error(e),
    };
    let built = match spec.build() {
        Ok(l) => l,
        Err(e) => return usage_error(e),
    };
    let s = built.summary();
    if json {
        match serde_json::to_string_pretty(&s) {
            Ok(t) => outln!("{t}"),
            Err(e) => return usage_error(e),
        }
    } else {
        print_layout_text(&s);
    }
    if let Some(path) = png {
        if let Err(e) = r3dcgi::render::write_layout(&path, &built, 768) {
            eprintln!("error: {e}");
            return ExitCode::from(1);
        }
    }
    ExitCode::SUCCESS
}

fn print_layout_text(s: &r3dcgi::imaging::layout::LayoutSummary) {
    outln!("kind                 {}", s.kind);
    if let (Some(p), Some(q)) = (s.rings, s.sectors) {
        outln!("rings x sectors      {p} x {q}");
    }
    if let (Some(c), Some(r)) = (s.cols, s.rows) {
        outln!("cols x rows          {c} x {r}");
    }
    if let Some(r0) = s.r0_mm {
        outln!("fovea radius r0      {r0:.4} mm");
    }
    outln!("max radius           {:.4} mm", s.max_radius_mm);
    if let Some(e) = s.eps {
        outln!("growth factor eps    {e:.6}");
    }
    if let Some(p) = s.fovea_pitch_mm {
        outln!("fovea pitch          {p} mm");
    }
    outln!("mm per mirror        {:.6}", s.mm_per_mirror);
    outln!("fovea cells          {}", s.fovea_cells);
    outln!("periphery cells      {}", s.periphery_cells);
    outln!("total cells          {}", s.total_cells);
    outln!(
        "mirrors per cell     {} .. {}",
        s.mirrors_per_cell_min,
        s.mirrors_per_cell_max
    );
}
