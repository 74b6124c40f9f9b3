//! A small W3C WebDriver client (JSON over HTTP to chromedriver) for the viewer's browser test:
//! just the commands the test uses, on the blocking reqwest client the tests already have.

use serde_json::{json, Value};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const ELEMENT_KEY: &str = "element-6066-11e4-a52e-4f735466cecf";

/// The Debian chromium and chromedriver (or $VLOC_CHROMIUM / $VLOC_CHROMEDRIVER).
pub struct Browser {
    pub chromium: PathBuf,
    pub driver: PathBuf,
}

/// Find the browser. Under CI a missing one fails loudly (./setup.sh installs it); elsewhere the
/// test is skipped with a clear line.
pub fn browser() -> Option<Browser> {
    let pick = |var: &str, default: &str| std::env::var_os(var).map(PathBuf::from).unwrap_or_else(|| PathBuf::from(default));
    let b = Browser { chromium: pick("VLOC_CHROMIUM", "/usr/bin/chromium"), driver: pick("VLOC_CHROMEDRIVER", "/usr/bin/chromedriver") };
    let missing: Vec<String> = [&b.chromium, &b.driver].iter().filter(|p| !p.is_file()).map(|p| p.display().to_string()).collect();
    if missing.is_empty() {
        return Some(b);
    }
    if std::env::var_os("CI").is_some() {
        panic!("chromium not installed ({} missing): ./setup.sh installs the Debian packages chromium and chromium-driver", missing.join(", "));
    }
    eprintln!("skipped: chromium not installed ({} missing; apt-get install chromium chromium-driver)", missing.join(", "));
    None
}

pub struct Driver {
    child: Child,
    base: String,
    http: reqwest::blocking::Client,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Driver {
    /// Start chromedriver on a free loopback port and wait until it is ready.
    pub fn start(b: &Browser) -> Driver {
        let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let child = Command::new(&b.driver)
            .arg(format!("--port={port}"))
            .arg("--allowed-ips=127.0.0.1")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", b.driver.display()));
        let http = reqwest::blocking::Client::builder().timeout(Duration::from_secs(60)).build().unwrap();
        let base = format!("http://127.0.0.1:{port}");
        let t = Instant::now();
        loop {
            if let Ok(r) = http.get(format!("{base}/status")).send() {
                if r.json::<Value>().ok().is_some_and(|v| v["value"]["ready"] == true) {
                    break;
                }
            }
            assert!(t.elapsed() < Duration::from_secs(30), "chromedriver did not become ready");
            std::thread::sleep(Duration::from_millis(100));
        }
        Driver { child, base, http }
    }

    /// A headless session with a fresh profile and the network features that would call out off.
    pub fn session(&self, b: &Browser, profile: &Path, width: u32, height: u32) -> Session<'_> {
        let args = vec![
            "--headless".to_string(),
            "--no-sandbox".into(),
            "--disable-gpu".into(),
            "--disable-quic".into(),
            "--no-first-run".into(),
            "--disable-background-networking".into(),
            "--disable-component-update".into(),
            "--disable-sync".into(),
            "--disable-dev-shm-usage".into(),
            format!("--window-size={width},{height}"),
            format!("--user-data-dir={}", profile.display()),
        ];
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": b.chromium, "args": args},
            "goog:loggingPrefs": {"browser": "ALL"},
        }}});
        let v = self.post_raw("/session", &caps);
        let id = v["sessionId"].as_str().unwrap_or_else(|| panic!("no session: {v}")).to_string();
        Session { d: self, id }
    }

    fn post_raw(&self, path: &str, body: &Value) -> Value {
        let r = self.http.post(format!("{}{path}", self.base)).json(body).send().unwrap_or_else(|e| panic!("webdriver POST {path}: {e}"));
        let status = r.status();
        let v: Value = r.json().unwrap();
        assert!(status.is_success(), "webdriver POST {path} -> {status}: {v}");
        v["value"].clone()
    }
}

pub struct Session<'a> {
    d: &'a Driver,
    pub id: String,
}

impl Drop for Session<'_> {
    fn drop(&mut self) {
        let _ = self.d.http.delete(format!("{}/session/{}", self.d.base, self.id)).send();
    }
}

impl Session<'_> {
    fn post(&self, cmd: &str, body: Value) -> Value {
        self.d.post_raw(&format!("/session/{}/{cmd}", self.id), &body)
    }

    fn get(&self, cmd: &str) -> Value {
        let r = self.d.http.get(format!("{}/session/{}/{cmd}", self.d.base, self.id)).send().unwrap();
        let status = r.status();
        let v: Value = r.json().unwrap();
        assert!(status.is_success(), "webdriver GET {cmd} -> {status}: {v}");
        v["value"].clone()
    }

    pub fn goto(&self, url: &str) {
        self.post("url", json!({ "url": url }));
    }

    /// Run a script in the page (`return ...` gives the value).
    pub fn js(&self, script: &str, args: Value) -> Value {
        self.post("execute/sync", json!({ "script": script, "args": args }))
    }

    /// Poll a script until it returns something truthy (not null/false/""/0).
    pub fn wait_for(&self, what: &str, script: &str, timeout: Duration) -> Value {
        let t = Instant::now();
        loop {
            let v = self.js(script, json!([]));
            let truthy = match &v {
                Value::Null => false,
                Value::Bool(b) => *b,
                Value::String(s) => !s.is_empty(),
                Value::Number(n) => n.as_f64() != Some(0.0),
                _ => true,
            };
            if truthy {
                return v;
            }
            if t.elapsed() > timeout {
                let errors = self.js("return document.getElementById('console-errors').textContent", json!([]));
                panic!("timed out waiting for {what}; page errors: {errors}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn find(&self, css: &str) -> String {
        let v = self.post("element", json!({ "using": "css selector", "value": css }));
        v[ELEMENT_KEY].as_str().unwrap_or_else(|| panic!("no element {css}: {v}")).to_string()
    }

    pub fn click(&self, css: &str) {
        let e = self.find(css);
        self.post(&format!("element/{e}/click"), json!({}));
    }

    /// Type into an element; for `<input type=file>` the text is a local file path.
    pub fn send_keys(&self, css: &str, text: &str) {
        let e = self.find(css);
        self.post(&format!("element/{e}/value"), json!({ "text": text }));
    }

    /// A real mouse click at viewport coordinates.
    pub fn click_at(&self, x: f64, y: f64) {
        let actions = json!({"actions": [{"type": "pointer", "id": "mouse", "parameters": {"pointerType": "mouse"}, "actions": [
            {"type": "pointerMove", "duration": 0, "origin": "viewport", "x": x.round() as i64, "y": y.round() as i64},
            {"type": "pointerDown", "button": 0},
            {"type": "pointerUp", "button": 0},
        ]}]});
        self.post("actions", actions);
        self.d.http.delete(format!("{}/session/{}/actions", self.d.base, self.id)).send().unwrap();
    }

    /// Press one key (a WebDriver key code such as "\u{E014}" for ArrowRight) on the focused element.
    pub fn press(&self, key: &str) {
        let actions = json!({"actions": [{"type": "key", "id": "kb", "actions": [
            {"type": "keyDown", "value": key}, {"type": "keyUp", "value": key},
        ]}]});
        self.post("actions", actions);
    }

    pub fn screenshot(&self, path: &Path) -> usize {
        use base64::Engine;
        let b64 = self.get("screenshot");
        let bytes = base64::engine::general_purpose::STANDARD.decode(b64.as_str().unwrap()).unwrap();
        std::fs::write(path, &bytes).unwrap();
        bytes.len()
    }

    /// A Chrome DevTools command through chromedriver (e.g. device emulation).
    pub fn cdp(&self, cmd: &str, params: Value) -> Value {
        self.post("goog/cdp/execute", json!({ "cmd": cmd, "params": params }))
    }

    /// The browser's console log since the last call (chromedriver's log endpoint).
    pub fn browser_log(&self) -> Vec<Value> {
        self.post("se/log", json!({ "type": "browser" })).as_array().cloned().unwrap_or_default()
    }
}
