//! `vip view` and `vip teleop` in a real browser (headless Chromium over the DevTools
//! protocol): the viewer opens an episode, steps frames and its images and curves change; a
//! run's curves follow its metrics file; teleoperation drives the arm with key presses, saves
//! an episode and the dataset it writes passes `vip dataset check`.
//!
//! `VIP_SCREENSHOTS=DIR` keeps the screenshots in DIR (docs/images/ holds the committed ones)
//! and the teleoperated dataset in DIR/teleop-dataset (for tests/interop/lerobot_load.py).

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::browser::{Browser, Served};
use common::{run_ok, vip};
use serde_json::Value;
use vip_sim::env::TabletopEnv;
use vip_sim::scene::{CONTAINER_CENTER, CUBE_SIZE, TABLE_TOP_Z};
use vip_sim::task::TaskKind;

fn screenshot_path(tmp: &Path, name: &str) -> PathBuf {
    std::env::var_os("VIP_SCREENSHOTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| tmp.to_path_buf())
        .join(name)
}

const LOAD: Duration = Duration::from_secs(60);

/// A video-stored dataset with flows: frames come from decoding the episode's part of each MP4.
fn dataset(dir: &Path) -> PathBuf {
    let ds = dir.join("ds");
    run_ok(
        vip()
            .args(["collect", "--task", "move_box", "--image-size", "154x112", "--episodes", "2"])
            .args(["--storage", "video", "--workers", "2", "--out"])
            .arg(&ds),
    );
    run_ok(vip().args(["flows", "--tracker", "sim", "--workers", "2", "--dataset"]).arg(&ds));
    ds
}

/// `parent/name`, a new folder holding one file.
fn folder_with(parent: &Path, name: &str, file: &str, contents: &str) -> PathBuf {
    let dir = parent.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join(file), contents).unwrap();
    dir
}

/// `vip view PATHS` on a free port.
fn view(paths: &[&Path]) -> Served {
    let mut c = vip();
    c.args(["view", "--port", "0"]).args(paths);
    Served::start(c)
}

fn canvas(b: &mut Browser, selector: &str) -> String {
    b.eval(&format!("document.querySelector('{selector}').toDataURL()"))
        .as_str()
        .unwrap()
        .to_string()
}

#[test]
fn the_viewer_steps_an_episode_and_its_images_and_curves_follow() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    // A run whose metrics grow while the page is open.
    let run = folder_with(
        tmp.path(),
        "run",
        "metrics.jsonl",
        "{\"step\":1,\"loss\":2.0}\n{\"step\":2,\"loss\":1.5}\n",
    );
    let server = view(&[&ds, &run]);
    let mut b = Browser::open(&server.url, 1400, 1000);
    b.wait_for("vip.episode && vip.shownT === 0", LOAD, "episode 0 drawn");
    let length = b.eval("vip.length").as_u64().unwrap();
    assert!(length > 20, "{length} frames");
    assert_eq!(b.eval("vip.episode.cameras.length"), 4);
    let size = "(c => [c.width, c.height])(document.querySelector('canvas.camera'))";
    assert_eq!(b.eval(size), serde_json::json!([308, 224]), "a camera is drawn at twice its size");
    assert_eq!(b.eval("vip.episode.flows"), true, "the flows overlay is offered");
    let panels: Vec<String> =
        serde_json::from_value(b.eval("vip.episode.panels.map(p => p.name)")).unwrap();
    for want in ["action", "observation.state", "progress"] {
        assert!(panels.iter().any(|p| p == want), "{want} in {panels:?}");
    }
    let (front0, curve0) = (canvas(&mut b, "canvas.camera"), canvas(&mut b, ".panel canvas"));

    // Ten frames on with the keyboard: every camera and the curves' cursor move.
    let mut waits = Vec::new();
    for k in 1..=10 {
        let t0 = Instant::now();
        b.press("ArrowRight");
        b.wait_for(&format!("vip.shownT === {k}"), LOAD, "the next frame");
        waits.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let (front10, curve10) = (canvas(&mut b, "canvas.camera"), canvas(&mut b, ".panel canvas"));
    assert_ne!(front0, front10, "the camera image changed");
    assert_ne!(curve0, curve10, "the curves' cursor moved");
    waits.sort_by(f64::total_cmp);
    println!(
        "key to drawn frame (4 cameras, 154x112): median {:.0} ms, max {:.0} ms",
        waits[5], waits[9]
    );

    // Shift+→ is not needed: End, then back; the slider follows.
    b.press("End");
    b.wait_for(&format!("vip.shownT === {}", length - 1), LOAD, "the last frame");
    assert_eq!(b.eval("+document.querySelector('#slider').value"), length - 1);
    b.press("Home");
    b.wait_for("vip.shownT === 0", LOAD, "the first frame");
    assert_eq!(canvas(&mut b, "canvas.camera"), front0, "frame 0 again is the same image");
    b.press("ArrowRight");
    b.press("ArrowRight");
    b.wait_for("vip.shownT === 2", LOAD, "frame 2");
    b.screenshot(&screenshot_path(tmp.path(), "view-dataset.png"));

    // ↓: the next episode.
    b.press("ArrowDown");
    b.wait_for("vip.episode.position === 1 && vip.shownT === 0", LOAD, "episode 1");
    assert_ne!(canvas(&mut b, "canvas.camera"), front0, "another episode, another image");

    // The run: its curve, then the lines appended while the page is open.
    b.eval("(() => { openSource(1); return 1; })()");
    b.wait_for(
        "document.querySelector('#run-status').textContent.includes('step 2')",
        LOAD,
        "the run",
    );
    std::fs::write(
        run.join("metrics.jsonl"),
        "{\"step\":1,\"loss\":2.0}\n{\"step\":2,\"loss\":1.5}\n{\"step\":3,\"loss\":0.9}\n",
    )
    .unwrap();
    b.wait_for(
        "document.querySelector('#run-status').textContent.includes('step 3')",
        LOAD,
        "the live update",
    );
    assert_eq!(b.eval("vip.lastError"), Value::Null);

    // Another site's page may not press the buttons; the app's own page (and curl) may.
    let post = |origin: Option<&str>| -> String {
        use std::io::{Read, Write};
        let addr = server.url.trim_start_matches("http://").trim_end_matches('/').to_string();
        let mut c = std::net::TcpStream::connect(&addr).unwrap();
        let origin = origin.map(|o| format!("Origin: {o}\r\n")).unwrap_or_default();
        write!(c, "POST /api/teleop/finish HTTP/1.1\r\nHost: {addr}\r\n{origin}Content-Length: 0\r\nConnection: close\r\n\r\n").unwrap();
        let mut reply = String::new();
        c.read_to_string(&mut reply).unwrap();
        reply.lines().next().unwrap_or("").to_string()
    };
    let own = server.url.trim_end_matches('/').to_string();
    assert!(post(Some("http://evil.example")).contains("403"), "a cross-site POST is refused");
    let (from_page, from_curl) = (post(Some(&own)), post(None));
    // Both pass the check and are answered by the route (404: this is no teleop session).
    for reply in [from_page, from_curl] {
        assert!(reply.starts_with("HTTP/1.1 404"), "{reply}");
    }
}

/// Moves the target to `goal` (x, y, z, yaw) by holding keys, reading the status as it goes;
/// Shift (a quarter of the speed) within 2.5 cm of the goal, as a person lines up a grasp.
fn drive_to(b: &mut Browser, goal: [f64; 4], tol: [f64; 4]) -> Value {
    const KEYS: [(&str, &str); 4] = [("w", "s"), ("a", "d"), ("r", "f"), ("q", "e")];
    let mut held: [Option<&str>; 4] = [None; 4];
    let mut slow = false;
    let t0 = Instant::now();
    loop {
        let s = b.eval("fetch('api/teleop/state').then(r => r.json())");
        let now = [
            s["target"][0].as_f64().unwrap(),
            s["target"][1].as_f64().unwrap(),
            s["target"][2].as_f64().unwrap(),
            s["yaw"].as_f64().unwrap(),
        ];
        let near =
            (0..3).all(|i| (now[i] - goal[i]).abs() < 0.025) && (now[3] - goal[3]).abs() < 0.15;
        if near != slow {
            if near {
                b.key_down("Shift");
            } else {
                b.key_up("Shift");
            }
            slow = near;
        }
        let mut done = true;
        for i in 0..4 {
            let want = if now[i] < goal[i] - tol[i] {
                Some(KEYS[i].0)
            } else if now[i] > goal[i] + tol[i] {
                Some(KEYS[i].1)
            } else {
                None
            };
            done &= want.is_none();
            if want != held[i] {
                if let Some(k) = held[i] {
                    b.key_up(k);
                }
                if let Some(k) = want {
                    b.key_down(k);
                }
                held[i] = want;
            }
        }
        if done || s["phase"] != "running" {
            if slow {
                b.key_up("Shift");
            }
            return s;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "the target never reached {goal:?}: {s}");
        // Look again in 20 ms, as a person would: polling flat out would load the two cores
        // that the simulator and the browser share, and the latency measured with them.
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits until the hand is within 6 mm of its target (the arm follows with a lag), or has
/// stopped short of it (a held cube touching the container's wall), for at most two seconds.
fn settle(b: &mut Browser) {
    let t0 = Instant::now();
    let mut last: Option<Vec<f64>> = None;
    while t0.elapsed() < Duration::from_secs(2) {
        let s = b.eval("fetch('api/teleop/state').then(r => r.json())");
        let v = |k: &str| -> Vec<f64> { serde_json::from_value(s[k].clone()).unwrap() };
        let (hand, target) = (v("hand"), v("target"));
        let dist = |a: &[f64], b: &[f64]| {
            a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt()
        };
        let still = last.as_ref().is_some_and(|l| dist(l, &hand) < 0.0005);
        if dist(&hand, &target) < 0.006 || still || s["phase"] != "running" {
            return;
        }
        last = Some(hand);
        std::thread::sleep(Duration::from_millis(150));
    }
}

#[test]
fn teleoperation_by_keys_records_an_episode_the_dataset_tools_read() {
    let tmp = tempfile::tempdir().unwrap();
    let out = screenshot_path(tmp.path(), "teleop-dataset");
    let _ = std::fs::remove_dir_all(&out);
    let seed = 3;
    // Where the cube is: the same layout the session will show (layouts follow the seed).
    let (cube, cube_yaw) = {
        let mut env = TabletopEnv::new(TaskKind::MoveBox).unwrap();
        let layout = env.reset(seed);
        let c = layout.instruction.target;
        (env.cube_pos(c), env.cube_yaw(c))
    };
    let server = Served::start({
        let mut c = vip();
        c.args(["teleop", "--task", "move_box", "--port", "0", "--seed", &seed.to_string()])
            .arg("--out")
            .arg(&out);
        c
    });
    let mut b = Browser::open(&server.url, 1400, 900);
    b.wait_for("vip.teleop && vip.teleop.frames > 0", LOAD, "the first frame");
    b.press("Enter");
    b.wait_for("vip.teleop.status.phase === 'running'", LOAD, "the episode to start");
    // A cube grasped across its faces: the hand's yaw among cube_yaw + k·90° nearest now.
    let yaw0 =
        b.eval("fetch('api/teleop/state').then(r => r.json()).then(s => s.yaw)").as_f64().unwrap();
    let quarter = std::f64::consts::FRAC_PI_2;
    let yaw = cube_yaw + ((yaw0 - cube_yaw) / quarter).round() * quarter;
    let tol = [0.004, 0.004, 0.004, 0.03];
    let high = TABLE_TOP_Z + 0.16;
    drive_to(&mut b, [cube[0], cube[1], high, yaw], tol);
    let grasp_z = cube[2].max(TABLE_TOP_Z + 0.014);
    drive_to(&mut b, [cube[0], cube[1], grasp_z, yaw], tol);
    settle(&mut b);
    b.press(" ");
    std::thread::sleep(Duration::from_millis(800));
    drive_to(&mut b, [cube[0], cube[1], high, yaw], tol);
    drive_to(&mut b, [CONTAINER_CENTER[0], CONTAINER_CENTER[1], high, yaw], tol);
    drive_to(
        &mut b,
        [CONTAINER_CENTER[0], CONTAINER_CENTER[1], TABLE_TOP_Z + CUBE_SIZE + 0.03, yaw],
        tol,
    );
    settle(&mut b);
    b.press(" ");
    let ended = b.wait_for(
        "fetch('api/teleop/state').then(r => r.json()).then(s => s.phase === 'ended' ? s : null)",
        LOAD,
        "the episode to end",
    );
    assert_eq!(ended["success"], true, "the task judged the episode a success: {ended}");
    b.wait_for("vip.teleop.status.phase === 'ended'", LOAD, "the page to show the end");
    b.screenshot(&screenshot_path(tmp.path(), "teleop.png"));
    let latencies: Vec<f64> = serde_json::from_value(b.eval("vip.teleop.latencies")).unwrap();
    assert!(latencies.len() >= 10, "{latencies:?}");
    let mut sorted = latencies.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    println!(
        "key to next frame (4 cameras, 154x112, {} presses): median {median:.0} ms, max {:.0} ms",
        sorted.len(),
        sorted[sorted.len() - 1]
    );
    b.press("Enter");
    b.wait_for(
        "vip.teleop.status.saved === 1 && vip.teleop.status.phase === 'ready'",
        LOAD,
        "the save",
    );
    // A second episode, started and discarded: not in the dataset.
    b.press("Enter");
    b.wait_for("vip.teleop.status.phase === 'running'", LOAD, "the second episode");
    b.press("Backspace");
    b.wait_for("vip.teleop.status.discarded === 1", LOAD, "the discard");
    // Ctrl+C in the terminal (to the whole group, ffmpeg's encoders included) writes what
    // was saved, as Finish on the page does.
    server.interrupt();
    let (status, rest) = server.wait(Duration::from_secs(60));
    assert!(status.success(), "vip teleop exited with {status}: {rest}");
    assert!(rest.contains("1 episodes") && rest.contains("(1 discarded)"), "{rest}");
    let check = run_ok(vip().args(["dataset", "check"]).arg(&out));
    assert!(check.trim().ends_with(": valid"), "{check}");
    let info = |ds: &Path| -> Value {
        let text = run_ok(vip().args(["dataset", "info", "--json"]).arg(ds));
        serde_json::from_str(text.lines().last().unwrap()).unwrap()
    };
    let teleop = info(&out);
    assert_eq!(teleop["episodes"], 1, "{teleop}");
    // The expert's dataset of the same task and size has the same features.
    let expert = tmp.path().join("expert");
    run_ok(
        vip()
            .args(["collect", "--task", "move_box", "--image-size", "154x112", "--episodes", "1"])
            .arg("--out")
            .arg(&expert),
    );
    assert_eq!(teleop["features"], info(&expert)["features"]);
}

#[test]
fn an_evaluation_shows_its_episodes_videos_and_an_experiment_its_report() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, run, ev) = (tmp.path().join("ds"), tmp.path().join("run"), tmp.path().join("eval"));
    common::collect_move_box(1, &ds);
    let tiny = ["--batch-size", "4", "--history", "1", "--chunk", "16"];
    run_ok(&mut common::finetune_tiny(&ds, 3, &run, &tiny));
    run_ok(
        vip()
            .args(["eval", "--episodes", "2", "--video-every", "1", "--checkpoint"])
            .arg(&run)
            .arg("--out")
            .arg(&ev),
    );
    // An experiment's report: a table, a chart next to it, and a script link that must not run.
    let report = "# Report\n\n| arm | success |\n|---|---|\n| scratch | 0.40 |\n| VIP | 0.55 |\n\n![chart](chart.png)\n\n[x](javascript:alert(1))\n";
    let exp = folder_with(tmp.path(), "exp", "report.md", report);
    run_ok(vip().arg("plot").arg(&run).arg("--out").arg(exp.join("chart.png")));
    let server = view(&[&ev, &exp]);
    let mut b = Browser::open(&server.url, 1400, 1000);
    b.wait_for(
        "vip.source && vip.source.kind === 'eval' && vip.shownT === 0",
        LOAD,
        "the first evaluation video",
    );
    assert_eq!(b.eval("document.querySelectorAll('#episodes .item').length"), 2);
    let verdicts = b.eval("[...document.querySelectorAll('#episodes .item span:first-child')].map(s => s.textContent).join('')");
    let want: String = {
        let report: Value =
            serde_json::from_slice(&std::fs::read(ev.join("eval.json")).unwrap()).unwrap();
        report["results"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| if r["success"] == true { '✓' } else { '✗' })
            .collect()
    };
    assert_eq!(verdicts, want.as_str(), "success / failure as eval.json has them");
    let frame0 = canvas(&mut b, "#eval-episode canvas");
    b.press("End");
    b.wait_for("vip.shownT === vip.length - 1", LOAD, "the video's last frame");
    assert_ne!(canvas(&mut b, "#eval-episode canvas"), frame0, "the video plays");
    b.screenshot(&screenshot_path(tmp.path(), "view-eval.png"));

    b.eval("(() => { openSource(1); return 1; })()");
    b.wait_for("document.querySelector('.report table')", LOAD, "the report");
    assert_eq!(b.eval("document.querySelectorAll('.report table tr').length"), 3);
    b.wait_for("document.querySelector('.report img') && document.querySelector('.report img').naturalWidth > 0", LOAD, "the chart");
    let href = b.eval(
        "[...document.querySelectorAll('.report a')].map(a => a.getAttribute('href')).join(' ')",
    );
    assert!(!href.as_str().unwrap().contains("javascript"), "{href}");
    assert_eq!(b.eval("vip.lastError"), Value::Null);
}
