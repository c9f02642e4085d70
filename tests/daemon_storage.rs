//! The daemon under storage faults: a write that fails with ENOSPC (a chunk, a result file, the
//! catalogue) ends the run `failed` with an error naming the file, ends its event stream and
//! frees the daemon; a run that does not fit is refused up front (507) and one that falls below
//! the reserve stops cleanly; the recovery of a run a crashed process left behind is retried
//! until it succeeds, writes only complete rows and reports how many it recovered. Faults come
//! from the storage layer's fault plans, and once from a real 8 MiB tmpfs filled to the brim.

mod common;

use common::daemon::{config, follow, problem, Daemon, WAIT};

use r3dcgi::daemon::Config;
use r3dcgi::storage::faults::{clear, inject, FaultPlan};
use r3dcgi::storage::{read_chunks, Catalogue, ChunkWriter, RunState, CHUNK_FILE};
use r3dcgi_sim::SimTiming;
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn retina() -> Value {
    json!({"kind": "retina", "rings": 8, "sectors": 40, "max_radius_mm": 25})
}

/// A config whose recovery retries come quickly and whose reserve the tests choose.
fn storage_config(data: &Path, reserve_bytes: u64, timing: SimTiming) -> Config {
    let mut c = config(data);
    c.storage.reserve_bytes = reserve_bytes;
    c.storage.recovery_retry_s = 0.2;
    c.sim_timing = timing;
    c
}

fn run_folder(data: &Path, id: &str) -> PathBuf {
    data.join("runs").join(id)
}

async fn metrics(d: &Daemon) -> String {
    d.get("/metrics").await.text().await.expect("metrics")
}

fn metric_value(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series))
        .and_then(|rest| rest.trim().split(' ').next())
        .and_then(|v| v.parse().ok())
}

/// Rows of an `.npy` array served by the daemon, after checking its length against its header.
fn npy_rows(bytes: &[u8], row_bytes: usize) -> usize {
    assert_eq!(&bytes[..6], b"\x93NUMPY");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + header_len]).expect("header text");
    let shape = header
        .split("'shape': (")
        .nth(1)
        .and_then(|r| r.split(')').next())
        .expect("shape");
    let rows: usize = shape
        .split(',')
        .next()
        .and_then(|r| r.trim().parse().ok())
        .expect("rows");
    assert_eq!(
        bytes.len(),
        10 + header_len + rows * row_bytes,
        "the file holds what its header declares ({header})"
    );
    rows
}

/// Starts a slow run and waits until it has stored its first patterns.
async fn running(d: &Daemon, ratio: f64) -> String {
    let id = d
        .post_run(&json!({"layout": retina(), "sampling_ratio": ratio, "seed": 3}))
        .await;
    d.wait_for(&id, |v| v["progress"]["done"].as_u64().unwrap_or(0) >= 5)
        .await;
    id
}

/// What every run ended by a storage fault must show: the final `state` event ends the stream,
/// a cancel is answered "already ended (failed)", the metrics count nothing running, and a new
/// run is accepted and succeeds once the disk has space again.
async fn assert_cleanly_ended(d: &Daemon, data: &Path, id: &str) {
    let events = follow(d, id, None).await;
    let last = events.last().expect("events");
    assert!(
        last.event == "state" || last.event == "snapshot",
        "{:?}",
        last.event
    );
    assert_eq!(last.data["state"], "failed", "{:?}", last.data);
    let r = d
        .post_json(&format!("/v1/runs/{id}/cancel"), &json!({}))
        .await;
    let p = problem(r, 409, "run-finished").await;
    assert_eq!(p["state"], "failed", "{p}");
    let m = metrics(d).await;
    assert_eq!(
        metric_value(&m, "r3dcgi_runs{state=\"running\"}"),
        Some(0.0),
        "{m}"
    );
    clear(data);
    let next = d
        .post_run(&json!({"layout": retina(), "sampling_ratio": 0.05}))
        .await;
    assert_eq!(d.wait_end(&next).await["state"], "succeeded");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chunk_write_that_fails_ends_the_run_failed_naming_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let d = Daemon::start(storage_config(&data, 0, SimTiming::Realistic)).await;
    let id = running(&d, 2.0).await;
    // Follow from the start, so the stream's end is seen as it happens.
    let follower = {
        let d = Daemon::external(&d.base);
        let id = id.clone();
        tokio::spawn(async move { follow(&d, &id, None).await })
    };
    // The disk fills: the next chunk and the arrays written at the end cannot be written.
    inject(
        &data,
        FaultPlan {
            no_space_on_files: vec![CHUNK_FILE.into(), "histograms.npy".into()],
            ..FaultPlan::default()
        },
    );
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "failed", "{run}");
    let error = &run["error"];
    assert_eq!(error["device"], "storage", "{error}");
    assert_eq!(error["kind"], "storage-no-space", "{error}");
    let message = error["message"].as_str().expect("message");
    assert!(message.contains(CHUNK_FILE), "{message}");
    assert!(message.contains("No space left on device"), "{message}");
    let streamed = tokio::time::timeout(WAIT, follower)
        .await
        .expect("the stream ends")
        .expect("follower");
    let last = streamed.last().expect("events");
    assert_eq!(last.event, "state");
    assert_eq!(last.data["state"], "failed");
    // No results could be written: the arrays are not there (404), not half there.
    problem(
        d.get(&format!("/v1/runs/{id}/histograms.npy")).await,
        404,
        "result-not-found",
    )
    .await;
    problem(
        d.get(&format!("/v1/runs/{id}/summary.json")).await,
        404,
        "result-not-found",
    )
    .await;
    let folder = run_folder(&data, &id);
    assert!(!folder.join("histograms.npy.tmp").exists());
    let m = metrics(&d).await;
    assert!(
        metric_value(
            &m,
            "r3dcgi_storage_failures_total{file=\"histograms.chunks\"}"
        )
        .is_some_and(|n| n >= 1.0),
        "{m}"
    );
    assert!(
        metric_value(&m, "r3dcgi_storage_failures_total{file=\"histograms.npy\"}")
            .is_some_and(|n| n >= 1.0),
        "{m}"
    );
    // The chunks stored before the fault are intact.
    let stored = read_chunks(&folder).expect("chunks");
    assert!(
        stored.patterns >= 5 && stored.damage.is_none(),
        "{stored:?}"
    );
    assert_cleanly_ended(&d, &data, &id).await;
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_catalogue_that_cannot_be_written_still_shows_the_truth_and_stores_it_later() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let c = storage_config(&data, 0, SimTiming::Realistic);
    let d = Daemon::start(c.clone()).await;
    let id = running(&d, 2.0).await;
    inject(&data, FaultPlan::no_space_on_file("catalogue.sqlite"));
    let run = d.wait_end(&id).await;
    // The database still says running; the API says what happened.
    assert_eq!(run["state"], "failed", "{run}");
    assert_eq!(run["error"]["operation"], "update_catalogue", "{run}");
    assert_eq!(run["error"]["kind"], "storage-no-space", "{run}");
    assert!(
        run["error"]["message"]
            .as_str()
            .is_some_and(|m| m.contains("catalogue.sqlite")),
        "{run}"
    );
    let listed = d.get_json("/v1/runs?state=running").await;
    assert_eq!(listed["runs"].as_array().map(Vec::len), Some(0), "{listed}");
    let listed = d.get_json("/v1/runs?state=failed").await;
    assert_eq!(listed["runs"][0]["id"], id.as_str(), "{listed}");
    // The results were written (only the catalogue is full) and are served complete.
    let h = d.get(&format!("/v1/runs/{id}/histograms.npy")).await;
    assert_eq!(h.status(), StatusCode::OK);
    let rows = npy_rows(&h.bytes().await.expect("body"), 1024 * 4);
    assert_eq!(
        Some(rows as u64),
        run["summary"]["patterns_completed"].as_u64()
    );
    // A new run cannot be recorded while the catalogue is full.
    let r = d
        .post_json(
            "/v1/runs",
            &json!({"layout": retina(), "sampling_ratio": 0.05}),
        )
        .await;
    let p = problem(r, 500, "storage").await;
    assert!(p["detail"].as_str().is_some(), "{p}");
    let m = metrics(&d).await;
    assert!(
        metric_value(
            &m,
            "r3dcgi_storage_failures_total{file=\"catalogue.sqlite\"}"
        )
        .is_some_and(|n| n >= 1.0),
        "{m}"
    );
    let id2 = id.clone();
    assert_cleanly_ended(&d, &data, &id2).await;
    // The retry wrote the final state: the database itself now says failed.
    let deadline = Instant::now() + WAIT;
    loop {
        let stored = Catalogue::open(&data.join("catalogue.sqlite"))
            .expect("catalogue")
            .get(&id)
            .expect("get")
            .expect("row");
        if stored.state == RunState::Failed {
            assert_eq!(stored.error.as_ref(), Some(&run["error"]));
            break;
        }
        assert!(Instant::now() < deadline, "never stored: {stored:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    d.stop().await;
    // And a restart does not mistake it for an interrupted run.
    let d = Daemon::start(c).await;
    assert_eq!(
        d.get_json(&format!("/v1/runs/{id}")).await["state"],
        "failed"
    );
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_that_does_not_fit_is_refused_and_one_below_the_reserve_stops_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let reserve = 64 * 1024 * 1024;
    let d = Daemon::start(storage_config(&data, reserve, SimTiming::Realistic)).await;
    // 70 MB free, 64 MiB of it reserved: a run estimated at a few megabytes does not fit.
    inject(&data, FaultPlan::free_space(reserve + 1_000_000));
    let body = json!({"layout": retina(), "sampling_ratio": 2.0});
    let p = problem(
        d.post_json("/v1/runs", &body).await,
        507,
        "insufficient-storage",
    )
    .await;
    let detail = p["detail"].as_str().expect("detail");
    assert!(detail.contains("storage.reserve_bytes"), "{detail}");
    assert!(
        detail.contains(&(reserve + 1_000_000).to_string()),
        "{detail}"
    );
    assert_eq!(
        d.get_json("/v1/runs").await["runs"]
            .as_array()
            .map(Vec::len),
        Some(0),
        "a refused run leaves nothing behind"
    );
    // With room it starts; when free space falls below the reserve it stops, data kept.
    inject(&data, FaultPlan::free_space(10 * reserve));
    let id = running(&d, 2.0).await;
    inject(&data, FaultPlan::free_space(reserve - 1));
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "failed", "{run}");
    assert_eq!(run["error"]["kind"], "storage-reserve", "{run}");
    assert!(
        run["error"]["message"]
            .as_str()
            .is_some_and(|m| m.contains("below the reserve")),
        "{run}"
    );
    let kept = run["summary"]["patterns_completed"].as_u64().expect("kept");
    assert!(kept >= 5, "{run}");
    let h = d.get(&format!("/v1/runs/{id}/histograms.npy")).await;
    assert_eq!(h.status(), StatusCode::OK);
    assert_eq!(
        npy_rows(&h.bytes().await.expect("body"), 1024 * 4) as u64,
        kept
    );
    assert_eq!(run["progress"]["done"].as_u64(), Some(kept), "{run}");
    assert_cleanly_ended(&d, &data, &id).await;
    d.stop().await;
}

/// Rewrites a finished run's folder into what a crash mid-run leaves: the chunk file (in chunks
/// of 37 patterns, the last one torn), no arrays, no summary, and the catalogue saying running
/// with more patterns done than complete chunks hold. Returns the rows that survive.
fn crash_leftovers(data: &Path, id: &str) -> (usize, u64) {
    let folder = run_folder(data, id);
    let read = read_chunks(&folder).expect("chunks");
    std::fs::remove_file(folder.join(CHUNK_FILE)).expect("remove chunks");
    let words = read.cells.div_ceil(64);
    let mut w = ChunkWriter::create(&folder, read.cells, read.bins).expect("writer");
    let mut chunk_ends = Vec::new();
    for m in 0..read.patterns {
        w.append(
            &read.pattern_words[m * words..(m + 1) * words],
            &read.counts[m * read.bins..(m + 1) * read.bins],
            read.saturated[m],
        )
        .expect("append");
        if (m + 1) % 37 == 0 || m + 1 == read.patterns {
            w.flush().expect("flush");
            let len = std::fs::metadata(folder.join(CHUNK_FILE))
                .expect("len")
                .len();
            chunk_ends.push((len, m + 1));
        }
    }
    drop(w);
    // Tear the last chunk in the middle.
    let (end, _) = chunk_ends[chunk_ends.len() - 1];
    let (prev_end, survivors) = chunk_ends[chunk_ends.len() - 2];
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(folder.join(CHUNK_FILE))
        .expect("open");
    f.set_len((prev_end + end) / 2).expect("tear");
    drop(f);
    for name in [
        "patterns.npy",
        "histograms.npy",
        "saturated.npy",
        "summary.json",
    ] {
        let _ = std::fs::remove_file(folder.join(name));
    }
    let cat = Catalogue::open(&data.join("catalogue.sqlite")).expect("catalogue");
    let now = r3dcgi::storage::now_unix_s();
    cat.set_state(id, RunState::Running, now).expect("running");
    cat.set_progress(id, read.patterns as u64, read.patterns as u64, now)
        .expect("progress");
    (survivors, read.patterns as u64)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recovery_after_a_restart_is_retried_until_it_succeeds_and_reports_what_it_recovered() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let c = storage_config(&data, 0, SimTiming::Fast);
    let d = Daemon::start(c.clone()).await;
    let id = d
        .post_run(&json!({"layout": retina(), "sampling_ratio": 0.5, "seed": 9}))
        .await;
    assert_eq!(d.wait_end(&id).await["state"], "succeeded");
    d.stop().await;
    let (survivors, total) = crash_leftovers(&data, &id);
    assert!(survivors > 0 && (survivors as u64) < total);

    // The disk is full when the daemon comes back: the recovery cannot write its arrays.
    inject(&data, FaultPlan::no_space_on_file("histograms.npy"));
    let d = Daemon::start(c).await;
    let run = d.get_json(&format!("/v1/runs/{id}")).await;
    assert_eq!(run["state"], "interrupted", "{run}");
    let message = run["error"]["message"]
        .as_str()
        .expect("an error that says why");
    assert!(
        message.contains("daemon restarted during the run"),
        "{message}"
    );
    assert!(
        message.contains("failed") && message.contains("histograms.npy"),
        "{message}"
    );
    assert_eq!(
        run["progress"]["done"].as_u64(),
        Some(survivors as u64),
        "{run}"
    );
    problem(
        d.get(&format!("/v1/runs/{id}/histograms.npy")).await,
        404,
        "result-not-found",
    )
    .await;
    let m = metrics(&d).await;
    assert!(
        metric_value(&m, "r3dcgi_storage_failures_total{file=\"histograms.npy\"}")
            .is_some_and(|n| n >= 1.0),
        "{m}"
    );

    // Space returns: the next retry recovers the complete chunks, and only those.
    clear(&data);
    let run = d
        .wait_for(&id, |v| {
            v["error"]["message"]
                .as_str()
                .is_some_and(|m| m.contains("patterns recovered"))
        })
        .await;
    assert_eq!(run["state"], "interrupted");
    assert_eq!(
        run["error"]["message"],
        format!("daemon restarted during the run; {survivors} of {total} patterns recovered")
    );
    assert_eq!(run["error"]["kind"], "interrupted");
    assert_eq!(run["progress"]["done"].as_u64(), Some(survivors as u64));
    assert_eq!(
        run["summary"]["patterns_completed"].as_u64(),
        Some(survivors as u64)
    );
    let h = d.get(&format!("/v1/runs/{id}/histograms.npy")).await;
    assert_eq!(h.status(), StatusCode::OK);
    assert_eq!(
        npy_rows(&h.bytes().await.expect("body"), 1024 * 4),
        survivors
    );
    let cells = read_chunks(&run_folder(&data, &id)).expect("chunks").cells;
    let p = d.get(&format!("/v1/runs/{id}/patterns.npy")).await;
    assert_eq!(npy_rows(&p.bytes().await.expect("body"), cells), survivors);
    let summary = d.get_json(&format!("/v1/runs/{id}/summary.json")).await;
    assert_eq!(summary["status"], "interrupted");
    assert_eq!(summary["error"], run["error"]);
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_truncated_array_left_by_an_older_version_is_not_served() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let d = Daemon::start(storage_config(&data, 0, SimTiming::Fast)).await;
    let id = d
        .post_run(&json!({"layout": retina(), "sampling_ratio": 0.2}))
        .await;
    assert_eq!(d.wait_end(&id).await["state"], "succeeded");
    let path = run_folder(&data, &id).join("histograms.npy");
    let bytes = std::fs::read(&path).expect("read");
    std::fs::write(&path, &bytes[..bytes.len() - 1000]).expect("truncate");
    problem(
        d.get(&format!("/v1/runs/{id}/histograms.npy")).await,
        404,
        "result-not-found",
    )
    .await;
    assert_eq!(
        d.get(&format!("/v1/runs/{id}/patterns.npy")).await.status(),
        StatusCode::OK
    );
    d.stop().await;
}

/// The reproduction on a real file system: an 8 MiB tmpfs that another writer fills
/// while a run is under way. Needs root (mount); skipped with a note otherwise.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_full_tmpfs_ends_the_run_failed_and_the_daemon_recovers_when_space_returns() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mnt = dir.path().join("tmpfs");
    std::fs::create_dir_all(&mnt).expect("mount point");
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=8m", "tmpfs"])
        .arg(&mnt)
        .output();
    match mounted {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            eprintln!(
                "skipped: mounting a tmpfs is not permitted here ({})",
                String::from_utf8_lossy(&o.stderr).trim()
            );
            return;
        }
        Err(e) => {
            eprintln!("skipped: `mount` cannot be run ({e})");
            return;
        }
    }
    struct Unmount(PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount")
                .arg("-l")
                .arg(&self.0)
                .status();
        }
    }
    let _unmount = Unmount(mnt.clone());
    let data = mnt.join("data");
    let c = storage_config(&data, 0, SimTiming::Realistic);
    let d = Daemon::start(c).await;
    // About 7 MB estimated: it fits, until another writer takes every free byte.
    let id = running(&d, 0.5).await;
    let ballast = mnt.join("ballast");
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&ballast).expect("ballast");
        let block = vec![0u8; 64 * 1024];
        while f.write_all(&block).is_ok() {}
        let _ = f.sync_all();
    }
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "failed", "{run}");
    let message = run["error"]["message"].as_str().expect("message");
    assert!(message.contains(&data.display().to_string()), "{message}");
    assert!(
        message.contains("No space left on device") || message.contains("disk is full"),
        "{message}"
    );
    // Results that were written are whole; the rest are absent, never short.
    for (file, row) in [("histograms.npy", 1024 * 4), ("saturated.npy", 1)] {
        let r = d.get(&format!("/v1/runs/{id}/{file}")).await;
        match r.status() {
            StatusCode::OK => {
                npy_rows(&r.bytes().await.expect("body"), row);
            }
            StatusCode::NOT_FOUND => {}
            other => panic!("{file}: {other}"),
        }
    }
    // A run that cannot fit now is refused up front.
    let p = problem(
        d.post_json(
            "/v1/runs",
            &json!({"layout": retina(), "sampling_ratio": 0.05}),
        )
        .await,
        507,
        "insufficient-storage",
    )
    .await;
    assert!(p["detail"].as_str().is_some());
    std::fs::remove_file(&ballast).expect("space returns");
    assert_cleanly_ended(&d, &data, &id).await;
    // The final state reached the database once there was room again.
    let deadline = Instant::now() + WAIT;
    loop {
        let stored = Catalogue::open(&data.join("catalogue.sqlite"))
            .expect("catalogue")
            .get(&id)
            .expect("get")
            .expect("row");
        if stored.state == RunState::Failed {
            break;
        }
        assert!(Instant::now() < deadline, "never stored: {stored:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    d.stop().await;
}
