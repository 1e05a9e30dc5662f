//! A headless Chromium driven over the DevTools protocol (one WebSocket, flattened page
//! session), for the viewer's browser tests: open a page, run JavaScript, press keys, take
//! screenshots. Chromium comes from Debian's apt (`make setup` installs it).

use std::io::{BufRead, BufReader, Read};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use base64::Engine;
use serde_json::{json, Value};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

/// The Chromium binary: `$VIP_CHROMIUM`, else `chromium` on the PATH.
fn chromium() -> String {
    std::env::var("VIP_CHROMIUM").unwrap_or_else(|_| "chromium".into())
}

/// A browser with one page open.
pub struct Browser {
    child: Child,
    _profile: tempfile::TempDir,
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    session: String,
    next_id: u64,
}

impl Browser {
    /// Starts Chromium headless with a `width` x `height` window and opens `url`.
    pub fn open(url: &str, width: u32, height: u32) -> Browser {
        let profile = tempfile::tempdir().unwrap();
        let mut child = Command::new(chromium())
            .args([
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--disable-extensions",
                "--mute-audio",
                "--remote-debugging-port=0",
                &format!("--window-size={width},{height}"),
                &format!("--user-data-dir={}", profile.path().display()),
                "about:blank",
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| {
                panic!("cannot start {} ({e}): `make setup` installs Debian's chromium", chromium())
            });
        // "DevTools listening on ws://127.0.0.1:PORT/devtools/browser/ID" on stderr.
        let stderr = child.stderr.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(|l| l.ok()) {
                if let Some(at) = line.find("ws://") {
                    let _ = tx.send(line[at..].trim().to_string());
                }
            }
        });
        let endpoint = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("chromium printed its DevTools endpoint within 60 s");
        let (ws, _) = tungstenite::connect(endpoint.as_str()).expect("DevTools WebSocket");
        if let MaybeTlsStream::Plain(s) = ws.get_ref() {
            s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        }
        let mut b = Browser { child, _profile: profile, ws, session: String::new(), next_id: 0 };
        let target = b.call("Target.createTarget", json!({ "url": "about:blank" }));
        let target_id = target["targetId"].as_str().unwrap().to_string();
        let attached =
            b.call("Target.attachToTarget", json!({ "targetId": target_id, "flatten": true }));
        b.session = attached["sessionId"].as_str().unwrap().to_string();
        b.call("Page.enable", json!({}));
        b.call("Runtime.enable", json!({}));
        b.call(
            "Emulation.setDeviceMetricsOverride",
            json!({ "width": width, "height": height, "deviceScaleFactor": 1, "mobile": false }),
        );
        b.call("Emulation.setFocusEmulationEnabled", json!({ "enabled": true }));
        b.call("Page.navigate", json!({ "url": url }));
        b
    }

    /// Sends one command (to the page once attached) and returns its result.
    pub fn call(&mut self, method: &str, params: Value) -> Value {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({ "id": id, "method": method, "params": params });
        if !self.session.is_empty() {
            msg["sessionId"] = json!(self.session);
        }
        self.ws.send(Message::text(msg.to_string())).expect("send to DevTools");
        loop {
            let m = self.ws.read().expect("read from DevTools");
            let Message::Text(text) = m else { continue };
            let v: Value = serde_json::from_str(text.as_str()).unwrap();
            if v["id"] == json!(id) {
                if let Some(e) = v.get("error") {
                    panic!("{method} failed: {e}");
                }
                return v["result"].clone();
            }
        }
    }

    /// Evaluates `expr` in the page (promises awaited) and returns its value.
    pub fn eval(&mut self, expr: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({ "expression": expr, "awaitPromise": true, "returnByValue": true }),
        );
        if let Some(e) = r.get("exceptionDetails") {
            panic!("`{expr}` threw: {e}");
        }
        r["result"]["value"].clone()
    }

    /// Waits until `expr` is truthy, returning its value; panics after `timeout` with `what`.
    pub fn wait_for(&mut self, expr: &str, timeout: Duration, what: &str) -> Value {
        let t0 = Instant::now();
        loop {
            let v = self.eval(&format!(
                "(() => {{ try {{ return {expr}; }} catch (_) {{ return null; }} }})()"
            ));
            let truthy = !(v.is_null() || v == json!(false) || v == json!(0) || v == json!(""));
            if truthy {
                return v;
            }
            if t0.elapsed() > timeout {
                let err = self.eval("window.vip ? window.vip.lastError : null");
                panic!("timed out waiting for {what} ({expr}); page error: {err}");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn key_event(&mut self, kind: &str, key: &str) {
        let (code, vk, text) = key_codes(key);
        let mut params = json!({
            "type": kind, "key": key, "code": code,
            "windowsVirtualKeyCode": vk, "nativeVirtualKeyCode": vk,
        });
        if kind == "keyDown" && !text.is_empty() {
            params["text"] = json!(text);
        }
        self.call("Input.dispatchKeyEvent", params);
    }

    /// Presses `key` down (held until [`Browser::key_up`]).
    pub fn key_down(&mut self, key: &str) {
        self.key_event("keyDown", key);
    }

    /// Releases `key`.
    pub fn key_up(&mut self, key: &str) {
        self.key_event("keyUp", key);
    }

    /// Presses and releases `key`.
    pub fn press(&mut self, key: &str) {
        self.key_down(key);
        self.key_up(key);
    }

    /// A PNG of the page, written to `path`.
    pub fn screenshot(&mut self, path: &Path) {
        let r = self.call("Page.captureScreenshot", json!({ "format": "png" }));
        let png =
            base64::engine::general_purpose::STANDARD.decode(r["data"].as_str().unwrap()).unwrap();
        assert!(png.starts_with(b"\x89PNG"), "a PNG screenshot");
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).unwrap();
        }
        std::fs::write(path, png).unwrap();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// DevTools' `code`, virtual key code and text of a key.
fn key_codes(key: &str) -> (String, u32, String) {
    match key {
        "ArrowLeft" => ("ArrowLeft".into(), 37, String::new()),
        "ArrowUp" => ("ArrowUp".into(), 38, String::new()),
        "ArrowRight" => ("ArrowRight".into(), 39, String::new()),
        "ArrowDown" => ("ArrowDown".into(), 40, String::new()),
        "Home" => ("Home".into(), 36, String::new()),
        "End" => ("End".into(), 35, String::new()),
        "Enter" => ("Enter".into(), 13, "\r".into()),
        "Backspace" => ("Backspace".into(), 8, String::new()),
        " " => ("Space".into(), 32, " ".into()),
        "Shift" => ("ShiftLeft".into(), 16, String::new()),
        k if k.len() == 1 && k.chars().all(|c| c.is_ascii_alphabetic()) => {
            let c = k.chars().next().unwrap().to_ascii_uppercase();
            (format!("Key{c}"), c as u32, k.into())
        }
        other => panic!("no key code for {other:?}"),
    }
}

/// A server started as a child process that prints `NAME: http://ADDR/` first on stdout; killed
/// when dropped.
pub struct Served {
    pub child: Child,
    pub url: String,
    pub stdout: BufReader<ChildStdout>,
}

impl Served {
    /// Starts `cmd` (stdout piped) in a process group of its own, as a terminal starts a job,
    /// and waits for its address line.
    pub fn start(mut cmd: Command) -> Served {
        use std::os::unix::process::CommandExt;
        let mut child =
            cmd.stdout(Stdio::piped()).process_group(0).spawn().expect("the server starts");
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        let url = line
            .split_whitespace()
            .find(|w| w.starts_with("http://"))
            .unwrap_or_else(|| {
                let _ = child.kill();
                panic!("no address on the first line: {line:?}")
            })
            .to_string();
        Served { child, url, stdout }
    }

    /// Ctrl+C in its terminal: SIGINT to its whole process group (ffmpeg children included).
    pub fn interrupt(&self) {
        let group = format!("-{}", self.child.id());
        let sent = Command::new("kill").args(["-INT", "--", &group]).status().unwrap();
        assert!(sent.success(), "kill -INT {group}");
    }

    /// Waits up to `timeout` for the process to exit by itself; its status and the rest of
    /// its stdout.
    pub fn wait(mut self, timeout: Duration) -> (std::process::ExitStatus, String) {
        let t0 = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                let mut rest = String::new();
                let _ = self.stdout.read_to_string(&mut rest);
                return (status, rest);
            }
            assert!(t0.elapsed() < timeout, "the server did not exit within {timeout:?}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
