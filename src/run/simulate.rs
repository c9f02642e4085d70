//! A whole run, from the prepared request to the written run folder: [`simulate`] on a
//! simulated rig, [`run_prepared`] on the rig of any backend (what `r3dcgi acquire` runs).

use super::folder::write_json;
use super::request::PreparedRun;
use super::request::{prepare, SimulateRequest};
use super::results::write_results;
use super::rig::open_rig;
use super::spec::Summary;
use crate::acquire::{acquire_with, RunControl};
use crate::daemon::hardware::HardwareDevices;
use crate::error::{Error, Result};
use r3dcgi_sim::Scene;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

/// Simulates a whole run on the physics simulator and writes the run folder.
/// `progress(done, total)` is called after each pattern; setting `stop` ends the run early with
/// status `interrupted`, keeping what was measured.
pub async fn simulate(
    req: &SimulateRequest,
    stop: Arc<AtomicBool>,
    progress: impl FnMut(usize, usize) + Send,
) -> Result<Summary> {
    let scene = Scene::load(&req.scene)?;
    let prepared = prepare(req, scene)?;
    run_prepared(prepared, None, &req.out, stop, progress, &|| Ok(())).await
}

/// Runs a prepared run on the rig of its backend ([`open_rig`]; `hardware` holds the devices of
/// the hardware backend) and writes the whole run folder into `out`: the spec before the first
/// pattern, then the raw data, the reconstruction and the summary. Setting `stop` ends the
/// acquisition early with status `interrupted`; the rig is made safe and what was measured is
/// kept, as on every other way out of the engine. `permit` is asked before the laser is armed
/// and between patterns (the interlock); a refusal fails the run safely.
pub async fn run_prepared(
    mut prepared: PreparedRun,
    hardware: Option<&HardwareDevices>,
    out: &Path,
    stop: Arc<AtomicBool>,
    progress: impl FnMut(usize, usize) + Send,
    permit: &(dyn Fn() -> std::result::Result<(), String> + Sync),
) -> Result<Summary> {
    let t_start = Instant::now();
    let (mut rig, emulated) = open_rig(&prepared, hardware).await?.into_parts();
    prepared.spec.devices = serde_json::to_value(rig.describe()).unwrap_or(serde_json::Value::Null);
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    write_json(&out.join("spec.json"), &prepared.spec)?;
    let m = prepared.plan.patterns;
    let mut progress = progress;
    let t_acq = Instant::now();
    let control = RunControl::with_flag(stop);
    let mut sink = |i: usize, _: &r3dcgi_drivers::Histogram| progress(i + 1, m);
    let outcome = acquire_with(
        &mut rig,
        &prepared.layout,
        &prepared.plan,
        &control,
        &mut sink,
        permit,
    )
    .await;
    let simulate_s = t_acq.elapsed().as_secs_f64();
    drop(rig);
    drop(emulated);
    write_results(out, &prepared, &outcome, simulate_s, t_start)
}
