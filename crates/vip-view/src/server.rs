//! The routes: the page and its assets (compiled into the binary), the JSON and images it
//! asks for, and teleoperation's controls and frame stream. Work that reads files or decodes
//! video runs on tokio's blocking pool, so a slow decode never stalls the frame stream.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use axum::extract::{Path, Query, Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};

use crate::dataset::DatasetView;
use crate::folders::{eval_view, folder_file, report_html, run_curves, VideoCache};
use crate::source::{Source, SourceKind};
use crate::teleop::{Button, Command, Teleop};
use crate::{Result, ViewError};

const INDEX_HTML: &str = include_str!("../assets/index.html");
const APP_JS: &str = include_str!("../assets/app.js");
const STYLE_CSS: &str = include_str!("../assets/style.css");

/// What the server shows: folders to view, or a teleoperation session.
pub struct App {
    sources: Vec<Source>,
    datasets: Vec<OnceLock<std::result::Result<Arc<DatasetView>, String>>>,
    videos: VideoCache,
    teleop: Option<Arc<Teleop>>,
    /// Changes with every start: frame URLs carry it, so a browser never shows another
    /// server's cached frames.
    session: u64,
}

impl App {
    /// Viewing `sources` (from [`crate::source::discover`]).
    pub fn view(sources: Vec<Source>) -> Self {
        let datasets = sources.iter().map(|_| OnceLock::new()).collect();
        Self { sources, datasets, videos: VideoCache::default(), teleop: None, session: now_ms() }
    }

    /// Teleoperating through `teleop`.
    pub fn teleop(teleop: Arc<Teleop>) -> Self {
        Self { teleop: Some(teleop), ..Self::view(Vec::new()) }
    }

    fn source(&self, id: usize) -> std::result::Result<&Source, Fail> {
        self.sources.get(id).ok_or_else(|| Fail::not_found(format!("no source {id}")))
    }

    fn source_of(&self, id: usize, kind: SourceKind) -> std::result::Result<PathBuf, Fail> {
        let s = self.source(id)?;
        if s.kind != kind {
            return Err(Fail::bad(format!("{} is not {kind:?}", s.name).to_lowercase()));
        }
        Ok(s.path.clone())
    }

    /// The dataset of source `id`, opened on first use.
    fn dataset(&self, id: usize) -> std::result::Result<Arc<DatasetView>, Fail> {
        let path = self.source_of(id, SourceKind::Dataset)?;
        self.datasets[id]
            .get_or_init(|| DatasetView::open(&path).map(Arc::new).map_err(|e| e.to_string()))
            .clone()
            .map_err(Fail::bad)
    }
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// An error as the page gets it: a status and one line of text.
struct Fail(StatusCode, String);

impl Fail {
    fn bad(msg: impl Into<String>) -> Self {
        Self(StatusCode::BAD_REQUEST, msg.into())
    }
    fn not_found(msg: impl Into<String>) -> Self {
        Self(StatusCode::NOT_FOUND, msg.into())
    }
}

impl From<ViewError> for Fail {
    fn from(e: ViewError) -> Self {
        match e {
            ViewError::Io(_) => Self::not_found(e.to_string()),
            _ => Self::bad(e.to_string()),
        }
    }
}

impl IntoResponse for Fail {
    fn into_response(self) -> Response {
        (self.0, [(header::CONTENT_TYPE, "text/plain; charset=utf-8")], self.1).into_response()
    }
}

type Reply = std::result::Result<Response, Fail>;
type Shared = State<Arc<App>>;

/// Runs `f` on the blocking pool.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> std::result::Result<T, Fail> + Send + 'static,
) -> std::result::Result<T, Fail> {
    tokio::task::spawn_blocking(f)
        .await
        .unwrap_or_else(|e| Err(Fail(StatusCode::INTERNAL_SERVER_ERROR, format!("failed: {e}"))))
}

fn image(bytes: Vec<u8>, mime: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(mime)),
            (header::CACHE_CONTROL, HeaderValue::from_static("private, max-age=3600")),
        ],
        bytes,
    )
        .into_response()
}

fn asset(body: &'static str, mime: &'static str) -> Response {
    ([(header::CONTENT_TYPE, mime)], body).into_response()
}

/// The routes: the page, one group per shown folder (`/api/sources/{id}/…`), and the
/// teleoperation session's (`/api/teleop/…`).
pub fn router(app: Arc<App>) -> Router {
    let sources = Router::new()
        .route("/episodes", get(episodes))
        .route("/episodes/{e}", get(episode))
        .route("/episodes/{e}/frames/{cam}/{t}", get(frame))
        .route("/episodes/{e}/flows/{t}", get(flows))
        .route("/metrics", get(metrics))
        .route("/eval", get(eval))
        .route("/eval/{k}/frames/{t}", get(eval_frame))
        .route("/report", get(report))
        .route("/file/{*path}", get(file));
    let teleop = Router::new()
        .route("/state", get(teleop_state))
        .route("/frame", get(teleop_frame))
        .route("/command", post(teleop_command))
        .route("/{button}", post(teleop_button));
    Router::new()
        .route("/", get(|| async { asset(INDEX_HTML, "text/html; charset=utf-8") }))
        .route("/app.js", get(|| async { asset(APP_JS, "text/javascript; charset=utf-8") }))
        .route("/style.css", get(|| async { asset(STYLE_CSS, "text/css; charset=utf-8") }))
        .route("/api/info", get(info))
        .nest("/api/sources/{id}", sources)
        .nest("/api/teleop", teleop)
        .fallback(|| async { Fail::not_found("no such page") })
        .layer(middleware::from_fn(same_origin))
        .with_state(app)
}

/// A POST sent by another site's page (the browser names it in `Origin`) is refused: only
/// this app's own page presses the buttons. Tools that send no `Origin` (curl) still may.
async fn same_origin(req: Request, next: Next) -> Response {
    if req.method() == Method::POST {
        let header_str = |name| req.headers().get(name).and_then(|v: &HeaderValue| v.to_str().ok());
        if let Some(origin) = header_str(header::ORIGIN) {
            let host = header_str(header::HOST).unwrap_or("");
            if origin.strip_prefix("http://") != Some(host) {
                let msg =
                    format!("a request from {origin} is refused: only this app's page may send it");
                return Fail(StatusCode::FORBIDDEN, msg).into_response();
            }
        }
    }
    next.run(req).await
}

async fn info(State(app): Shared) -> Json<Value> {
    Json(json!({
        "mode": if app.teleop.is_some() { "teleop" } else { "view" },
        "session": app.session,
        "sources": app.sources,
        "teleop": app.teleop.as_ref().map(|t| t.status()),
    }))
}

async fn episodes(State(app): Shared, Path(id): Path<usize>) -> Reply {
    blocking(move || {
        let ds = app.dataset(id)?;
        let d = ds.dataset();
        Ok(Json(json!({
            "fps": d.info.fps,
            "total_frames": d.info.total_frames,
            "robot_type": d.info.robot_type,
            "episodes": ds.episodes(),
        }))
        .into_response())
    })
    .await
}

async fn episode(State(app): Shared, Path((id, e)): Path<(usize, usize)>) -> Reply {
    blocking(move || Ok(Json(app.dataset(id)?.episode(e)?).into_response())).await
}

async fn frame(
    State(app): Shared,
    Path((id, e, cam, t)): Path<(usize, usize, String, usize)>,
) -> Reply {
    blocking(move || {
        let (bytes, mime) = app.dataset(id)?.frame(e, &cam, t)?;
        Ok(image(bytes, mime))
    })
    .await
}

async fn flows(State(app): Shared, Path((id, e, t)): Path<(usize, usize, usize)>) -> Reply {
    blocking(move || Ok(Json(app.dataset(id)?.flows_at(e, t)?).into_response())).await
}

async fn metrics(State(app): Shared, Path(id): Path<usize>) -> Reply {
    blocking(move || {
        let dir = app.source_of(id, SourceKind::Run)?;
        Ok(Json(run_curves(&dir)?).into_response())
    })
    .await
}

async fn eval(State(app): Shared, Path(id): Path<usize>) -> Reply {
    blocking(move || {
        let dir = app.source_of(id, SourceKind::Eval)?;
        Ok(Json(eval_view(&dir)?).into_response())
    })
    .await
}

async fn eval_frame(State(app): Shared, Path((id, k, t)): Path<(usize, usize, usize)>) -> Reply {
    blocking(move || {
        let dir = app.source_of(id, SourceKind::Eval)?;
        let view = eval_view(&dir)?;
        let name = view
            .videos
            .get(&k)
            .ok_or_else(|| Fail::not_found(format!("episode {k} has no video")))?;
        let png = app.videos.frame_png(&dir.join("videos").join(name), t)?;
        Ok(image(png, "image/png"))
    })
    .await
}

async fn report(State(app): Shared, Path(id): Path<usize>) -> Reply {
    blocking(move || {
        let dir = app.source_of(id, SourceKind::Experiment)?;
        let html = report_html(&dir, &format!("api/sources/{id}/file/"))?;
        Ok(([(header::CONTENT_TYPE, "text/html; charset=utf-8")], html).into_response())
    })
    .await
}

async fn file(State(app): Shared, Path((id, path)): Path<(usize, String)>) -> Reply {
    blocking(move || {
        let dir = app.source(id)?.path.clone();
        let (bytes, mime) = folder_file(&dir, &path)?;
        Ok(([(header::CONTENT_TYPE, mime)], bytes).into_response())
    })
    .await
}

fn teleop_of(app: &App) -> std::result::Result<&Arc<Teleop>, Fail> {
    app.teleop.as_ref().ok_or_else(|| Fail::not_found("not a teleoperation session (vip teleop)"))
}

async fn teleop_state(State(app): Shared) -> Reply {
    Ok(Json(teleop_of(&app)?.status()).into_response())
}

#[derive(Deserialize)]
struct After {
    #[serde(default)]
    after: u64,
}

/// The first frame after `after`: waits up to a second for it (a long poll), then answers 204
/// so the page asks again.
async fn teleop_frame(State(app): Shared, Query(q): Query<After>) -> Reply {
    let mut frames = teleop_of(&app)?.frames();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(1);
    loop {
        let frame = frames.borrow_and_update().clone();
        // `after` past the newest frame: a page left open from an earlier session (whose ids
        // went higher) gets this session's frame at once.
        if frame.id != q.after && !frame.png.is_empty() {
            let id = HeaderValue::from(frame.id);
            return Ok((
                [
                    (header::CONTENT_TYPE, HeaderValue::from_static("image/png")),
                    (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
                    (header::HeaderName::from_static("x-frame"), id),
                ],
                frame.png.clone(),
            )
                .into_response());
        }
        match tokio::time::timeout_at(deadline, frames.changed()).await {
            Ok(Ok(())) => continue,
            _ => return Ok(StatusCode::NO_CONTENT.into_response()),
        }
    }
}

async fn teleop_command(State(app): Shared, Json(c): Json<Command>) -> Reply {
    let status = teleop_of(&app)?.command(c).await.map_err(Fail::bad)?;
    Ok(Json(status).into_response())
}

/// `start`, `save`, `discard` or `finish`.
async fn teleop_button(State(app): Shared, Path(button): Path<Button>) -> Reply {
    let status = teleop_of(&app)?.press(button).await.map_err(|e| Fail(StatusCode::CONFLICT, e))?;
    Ok(Json(status).into_response())
}

/// Serves `app` on 127.0.0.1:`port` (0: any free port) until Ctrl+C, or until a teleoperation
/// session finishes; `ready` gets the address once it listens.
pub fn serve(app: App, port: u16, ready: impl FnOnce(SocketAddr)) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| ViewError::Usage(format!("starting the server: {e}")))?;
    runtime.block_on(async move {
        let addr = SocketAddr::from(([127, 0, 0, 1], port));
        let listener = tokio::net::TcpListener::bind(addr).await.map_err(|e| {
            ViewError::Usage(format!("cannot listen on {addr}: {e} (try another --port)"))
        })?;
        let local = listener.local_addr().map_err(|e| ViewError::Usage(e.to_string()))?;
        let finished = app.teleop.as_ref().map(|t| t.finished());
        ready(local);
        let stop = async move {
            let session_over = async {
                match finished {
                    Some(mut f) => {
                        let _ = f.wait_for(Option::is_some).await;
                        // Let the page get the Finish reply and the last status.
                        tokio::time::sleep(Duration::from_millis(300)).await;
                    }
                    None => std::future::pending::<()>().await,
                }
            };
            let terminate = async {
                match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                    Ok(mut s) => {
                        s.recv().await;
                    }
                    Err(_) => std::future::pending::<()>().await,
                }
            };
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = terminate => {}
                _ = session_over => {}
            }
        };
        axum::serve(listener, router(Arc::new(app)))
            .with_graceful_shutdown(stop)
            .await
            .map_err(|e| ViewError::Usage(format!("serving: {e}")))
    })
}
