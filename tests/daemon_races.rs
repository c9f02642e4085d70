//! Races between concurrent clients of one daemon: many `preview.png` requests during a run
//! (none may fail), retries of one idempotent POST arriving together (all must get the same
//! run), and what a client sees right after SAFETY STOP or a cancel answers (the run already
//! ended everywhere, and the next POST judged on that).

mod common;

use common::daemon::{config, follow, problem, send, Daemon, TOKEN};

use r3dcgi_sim::SimTiming;
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::collections::BTreeMap;

fn retina_8x40() -> Value {
    json!({"kind": "retina", "rings": 8, "sectors": 40, "max_radius_mm": 25})
}

/// A run long enough (~640 patterns at ~5 ms each with realistic timing) to poke while it runs.
fn long_run() -> Value {
    json!({"layout": retina_8x40(), "sampling_ratio": 2.0, "seed": 3})
}

fn realistic(dir: &std::path::Path) -> r3dcgi::daemon::Config {
    let mut c = config(&dir.join("data"));
    c.sim_timing = SimTiming::Realistic;
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_previews_during_a_run_are_all_pngs() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = Daemon::start(realistic(dir.path())).await;
    let id = d.post_run(&long_run()).await;
    let url = d.url(&format!("/v1/runs/{id}/preview.png"));
    let status_url = d.url(&format!("/v1/runs/{id}"));
    // Clients that fetch the preview as fast as they can until the run ends.
    let clients = 12;
    let mut tasks = Vec::new();
    for _ in 0..clients {
        let client = d.client.clone();
        let url = url.clone();
        let status_url = status_url.clone();
        tasks.push(tokio::spawn(async move {
            let mut seen: Vec<(u16, String, String)> = Vec::new();
            loop {
                let r = send(client.get(&url).bearer_auth(TOKEN)).await;
                let status = r.status().as_u16();
                let ct = r
                    .headers()
                    .get("content-type")
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("")
                    .to_owned();
                let body = r.bytes().await.expect("body");
                let note = if status == 200 {
                    if body.get(1..4) == Some(b"PNG".as_slice()) {
                        String::new()
                    } else {
                        format!("a 200 that is not a PNG ({} bytes)", body.len())
                    }
                } else {
                    String::from_utf8_lossy(&body).into_owned()
                };
                seen.push((status, ct, note));
                let v: Value = send(client.get(&status_url).bearer_auth(TOKEN))
                    .await
                    .json()
                    .await
                    .expect("JSON");
                if !matches!(v["state"].as_str(), Some("queued") | Some("running")) {
                    return seen;
                }
            }
        }));
    }
    let mut answers = Vec::new();
    for t in tasks {
        let seen = t.await.expect("client task");
        answers.extend(seen);
    }
    let mut by_status: BTreeMap<String, usize> = BTreeMap::new();
    for (status, _, note) in &answers {
        let class = if *status == 200 && !note.is_empty() {
            "200-not-png".to_owned()
        } else {
            status.to_string()
        };
        *by_status.entry(class).or_default() += 1;
    }
    eprintln!(
        "{} preview requests from {clients} clients: {by_status:?}",
        answers.len()
    );
    for (status, ct, note) in answers {
        match status {
            200 => {
                assert_eq!(ct, "image/png");
                assert!(note.is_empty(), "{note}");
            }
            // Before the first histogram is stored the preview is the empty depth map, so
            // nothing but a PNG is ever right.
            _ => panic!("preview answered {status}: {note}"),
        }
    }
    assert!(
        by_status.get("200").copied().unwrap_or(0) > clients,
        "{by_status:?}"
    );
    let run = d.wait_end(&id).await;
    assert_eq!(run["state"], "succeeded", "{run}");
    // Once ended, the preview is the final depth map.
    let r = d.get(&format!("/v1/runs/{id}/preview.png")).await;
    assert_eq!(r.status(), StatusCode::OK);
    let png = r.bytes().await.expect("body");
    let depth = d.get(&format!("/v1/runs/{id}/depth.png")).await;
    assert_eq!(png, depth.bytes().await.expect("depth"));
    d.stop().await;
}

async fn post_with_key(d: &Daemon, key: &str, body: &Value) -> (u16, Value) {
    let r = send(
        d.client
            .post(d.url("/v1/runs"))
            .bearer_auth(TOKEN)
            .header("idempotency-key", key)
            .json(body),
    )
    .await;
    let status = r.status().as_u16();
    (status, r.json().await.expect("JSON"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_retries_with_one_idempotency_key_all_get_the_same_run() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = std::sync::Arc::new(Daemon::start(realistic(dir.path())).await);
    let trials = 20;
    let retries = 8;
    let mut failures = Vec::new();
    for trial in 0..trials {
        let key = format!("trial-{trial}");
        let body = json!({"layout": {"kind": "cartesian", "cols": 8, "rows": 8}, "sampling_ratio": 1.0, "seed": trial});
        let mut tasks = Vec::new();
        for _ in 0..retries {
            let d = d.clone();
            let key = key.clone();
            let body = body.clone();
            tasks.push(tokio::spawn(
                async move { post_with_key(&d, &key, &body).await },
            ));
        }
        let mut answers = Vec::new();
        for t in tasks {
            answers.push(t.await.expect("task"));
        }
        let ids: Vec<&str> = answers
            .iter()
            .filter(|(s, _)| *s == 202)
            .filter_map(|(_, v)| v["id"].as_str())
            .collect();
        let same = ids.len() == retries && ids.iter().all(|i| *i == ids[0]);
        if !same {
            failures.push(format!("trial {trial}: {answers:?}"));
        }
        // The same key with another body names the run it belongs to.
        let other = send(
            d.client
                .post(d.url("/v1/runs"))
                .bearer_auth(TOKEN)
                .header("idempotency-key", key.as_str())
                .json(&json!({"layout": {"kind": "cartesian", "cols": 8, "rows": 8}, "seed": 999})),
        )
        .await;
        problem(other, 422, "idempotency-key-reused").await;
        // Whatever started is stopped before the next trial, so each starts on an idle rig.
        let mut started: Vec<&str> = answers
            .iter()
            .filter_map(|(_, v)| v["id"].as_str())
            .collect();
        started.sort_unstable();
        started.dedup();
        for id in started {
            {
                let _ = d
                    .post_json(&format!("/v1/runs/{id}/cancel"), &json!({}))
                    .await;
                d.wait_end(id).await;
            }
        }
    }
    eprintln!(
        "{} of {trials} trials of {retries} concurrent retries did not all get the same run",
        failures.len()
    );
    assert!(failures.is_empty(), "{failures:#?}");
    match std::sync::Arc::try_unwrap(d) {
        Ok(d) => d.stop().await,
        Err(_) => panic!("the daemon is still shared"),
    }
}

fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.trim().parse().ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn when_safety_stop_answers_the_run_has_ended_everywhere_and_a_new_run_is_accepted() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = Daemon::start(realistic(dir.path())).await;
    for round in 0..3 {
        let id = d.post_run(&long_run()).await;
        d.wait_for(&id, |v| v["progress"]["done"].as_u64().unwrap_or(0) >= 20)
            .await;
        // A scrape while it runs, so a stale gauge would show below.
        let before = d.get("/metrics").await.text().await.expect("metrics");
        assert_eq!(
            metric(&before, "r3dcgi_runs{state=\"running\"}"),
            Some(1.0),
            "{before}"
        );
        let r = d.post_json("/v1/safety/stop", &json!({})).await;
        assert_eq!(r.status(), StatusCode::OK);
        let report: Value = r.json().await.expect("JSON");
        assert_eq!(report["stopped_run"], id.as_str(), "{report}");
        assert_eq!(report["laser_disarmed"], true, "{report}");
        // Right after the answer: ended in the API, with the reason.
        let run = d.get_json(&format!("/v1/runs/{id}")).await;
        assert_eq!(run["state"], "failed", "round {round}: {run}");
        assert_eq!(run["error"]["kind"], "safety-stop", "{run}");
        assert!(
            run["error"]["message"]
                .as_str()
                .is_some_and(|m| m.contains("safety stop") && m.contains("laser disarmed")),
            "{run}"
        );
        assert!(run["summary"]["patterns_completed"].as_u64().unwrap_or(0) >= 20);
        assert_eq!(report["run_state"], "failed", "{report}");
        assert!(report["unsafe_latched"].is_null(), "{report}");
        // ... in /metrics ...
        let after = d.get("/metrics").await.text().await.expect("metrics");
        assert_eq!(
            metric(&after, "r3dcgi_runs{state=\"running\"}"),
            Some(0.0),
            "{after}"
        );
        // ... and on its event stream, which ends with the final state.
        let events = follow(&d, &id, None).await;
        let last = events.last().expect("events");
        assert!(
            (last.event == "state" || last.event == "snapshot") && last.data["state"] == "failed",
            "{events:?}"
        );
        // The next POST is judged on the ended run: accepted.
        let next = d.post_run(&long_run()).await;
        assert_ne!(next, id);
        let r = d
            .post_json(&format!("/v1/runs/{next}/cancel"), &json!({}))
            .await;
        // A cancel answers 200 once the run has ended; then it reads ended and the rig is free.
        assert_eq!(r.status(), StatusCode::OK);
        let cancelled: Value = r.json().await.expect("JSON");
        assert_eq!(cancelled["state"], "cancelled", "{cancelled}");
        let run = d.get_json(&format!("/v1/runs/{next}")).await;
        assert_eq!(run["state"], "cancelled", "{run}");
        let again = d
            .post_json(
                "/v1/runs",
                &json!({"layout": {"kind": "cartesian", "cols": 8, "rows": 8}}),
            )
            .await;
        assert_eq!(again.status(), StatusCode::ACCEPTED, "round {round}");
        let v: Value = again.json().await.expect("JSON");
        d.wait_end(v["id"].as_str().expect("id")).await;
    }
    d.stop().await;
}
