//! A whole run on a simulated rig, from the request to the written run folder.

use super::folder::write_json;
use super::request::{prepare, SimulateRequest};
use super::results::write_results;
use super::rig::open_sim_rig;
use super::spec::Summary;
use crate::acquire::acquire;
use crate::error::{Error, Result};
use r3dcgi_sim::Scene;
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
    let t_start = Instant::now();
    let scene = Scene::load(&req.scene)?;
    let mut prepared = prepare(req, scene)?;
    let (mut rig, emulated) = open_sim_rig(&prepared, req.backend, &req.faults).await?;
    prepared.spec.devices = serde_json::to_value(rig.describe()).unwrap_or(serde_json::Value::Null);
    std::fs::create_dir_all(&req.out).map_err(|e| Error::io(&req.out, e))?;
    write_json(&req.out.join("spec.json"), &prepared.spec)?;
    let m = prepared.plan.patterns;
    let mut progress = progress;
    let t_acq = Instant::now();
    let outcome = acquire(&mut rig, &prepared.layout, &prepared.plan, stop, |i, _| {
        progress(i + 1, m)
    })
    .await;
    let simulate_s = t_acq.elapsed().as_secs_f64();
    drop(rig);
    drop(emulated);
    write_results(&req.out, &prepared, &outcome, simulate_s, t_start)
}
