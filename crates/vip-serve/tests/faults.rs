//! Faults and hostile input: idle sockets, floods of sockets, a message that decodes into
//! gigabytes, inputs and outputs out of range. No client can lock others out, and the server
//! stays up. All traffic is on 127.0.0.1; every loop is bounded in count and time.

mod common;

use std::io::{ErrorKind, Read};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use rmpv::Value;
use vip_nn::policy::PolicyIo;
use vip_nn::runner::{Intercept, PolicyBackend, PolicyRunner};
use vip_serve::msgpack::{self, f32_array, map, u8_array};
use vip_serve::protocol::parse_reply;
use vip_serve::{Connection, ServeError, ServerConfig, ServerHandle};

/// A field of this process's `/proc/self/status` (`Threads`, or `VmRSS`/`VmHWM` in KiB).
fn proc_status(field: &str) -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    status
        .lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("no {field} in /proc/self/status"))
}

/// Waits (at most `limit`) until `done` holds for the server's counters.
fn wait_for(
    server: &ServerHandle,
    limit: Duration,
    done: impl Fn(&vip_serve::ServerStats) -> bool,
) {
    let start = Instant::now();
    while !done(&server.stats()) && start.elapsed() < limit {
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn request(io: &PolicyIo, state: &[f32]) -> Vec<u8> {
    let shape = if state.len() == io.proprio_dim {
        vec![io.proprio_dim]
    } else {
        vec![io.history, io.proprio_dim]
    };
    msgpack::encode(&map(vec![
        ("observation.images.front", u8_array(&[28, 42, 3], &frame(42, 28, 1))),
        ("observation.images.hand", u8_array(&[28, 42, 3], &frame(42, 28, 2))),
        ("state", f32_array(&shape, state)),
        ("instruction.box", f32_array(&[4], &[0.2, 0.2, 0.5, 0.5])),
    ]))
}

/// Connects as a real client would: retries a refused or dropped attempt every 50 ms, for at
/// most `limit`.
fn connect_retrying(url: &str, limit: Duration) -> Connection {
    let start = Instant::now();
    loop {
        match Connection::open(url, None) {
            Ok(c) => return c,
            Err(e) if start.elapsed() < limit => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => panic!("no connection in {limit:?}: {e}"),
        }
    }
}

fn assert_actions(reply: &[u8], io: &PolicyIo) {
    let (out, _) = parse_reply(reply, io).expect("an action reply");
    assert!(out.actions.iter().all(|v| v.is_finite()), "{:?}", out.actions);
}

/// Whether the server closed `socket` (EOF or reset) within `wait`.
fn closed_by_server(mut socket: &TcpStream, wait: Duration) -> bool {
    socket.set_read_timeout(Some(wait)).unwrap();
    match socket.read(&mut [0u8; 16]) {
        Ok(0) => true,
        Ok(_) => false,
        Err(e) => !matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut),
    }
}

fn open_idle(addr: SocketAddr, n: usize) -> Vec<TcpStream> {
    (0..n).map(|_| TcpStream::connect(addr).expect("connect on loopback")).collect()
}

#[test]
fn idle_sockets_do_not_lock_real_clients_out() {
    let runner = runner();
    let io = runner.io().clone();
    let config = ServerConfig { max_clients: 4, ..ServerConfig::default() };
    let (deadline, max_pending) = (config.handshake_timeout, config.max_pending);
    let server = serve(runner, config);
    let (threads_before, rss_before) = (proc_status("Threads"), proc_status("VmRSS"));

    // 40 sockets that connect and never send a byte: ten times `max_clients`.
    let idle = open_idle(server.addr(), 40);
    // (On a machine slow enough to take a second over it, some are evicted, not shed.)
    wait_for(&server, Duration::from_secs(5), |s| s.pending as u64 + s.shed + s.evicted == 40);
    let stats = server.stats();
    let (threads, rss) = (proc_status("Threads"), proc_status("VmRSS"));
    eprintln!(
        "40 idle sockets: {} held in their handshake, {} closed at once; threads {} -> {} (+{}), RSS {} -> {} KiB (+{} KiB)",
        stats.pending,
        stats.shed,
        threads_before,
        threads,
        threads.saturating_sub(threads_before),
        rss_before,
        rss,
        rss.saturating_sub(rss_before)
    );
    assert_eq!(
        (stats.pending, stats.shed + stats.evicted, stats.active),
        (max_pending, 40 - max_pending as u64, 0)
    );
    assert!(
        threads.saturating_sub(threads_before) <= max_pending as u64,
        "{threads_before} -> {threads}"
    );

    // A real client gets in (an idle socket makes room for it) and gets actions, all within
    // the handshake deadline.
    let start = Instant::now();
    let mut client = connect_retrying(&server.url(), deadline);
    assert_actions(&client.call_raw(request(&io, &proprio(&io, 0.0))).unwrap(), &io);
    let took = start.elapsed();
    eprintln!("a real client connected and got actions in {took:?} (deadline {deadline:?})");
    assert!(took < deadline, "{took:?}");
    let stats = server.stats();
    assert!(stats.evicted >= 1 && stats.active == 1, "{stats:?}");

    // Past the deadline every idle socket is closed; the real client is still served.
    wait_for(&server, deadline + Duration::from_secs(3), |s| s.pending == 0);
    let stats = server.stats();
    assert_eq!(stats.pending, 0, "{stats:?}");
    assert!(stats.handshake_failures >= max_pending as u64 - 1, "{stats:?}");
    assert_actions(&client.call_raw(request(&io, &proprio(&io, 1.0))).unwrap(), &io);
    drop(idle);
}

#[test]
fn sockets_beyond_the_pending_limit_are_closed_at_once_and_threads_stay_bounded() {
    let runner = runner();
    let io = runner.io().clone();
    let config = ServerConfig { max_pending: 8, max_clients: 4, ..ServerConfig::default() };
    let server = serve(runner, config);
    let threads_before = proc_status("Threads");

    // A burst of 60 sockets: all fresh, so none is evicted; 52 are closed at once.
    let sockets = open_idle(server.addr(), 60);
    wait_for(&server, Duration::from_secs(5), |s| s.pending as u64 + s.shed + s.evicted == 60);
    let stats = server.stats();
    assert_eq!((stats.pending, stats.shed + stats.evicted), (8, 52), "{stats:?}");
    let threads = proc_status("Threads");
    assert!(
        stats.threads <= 8 && threads.saturating_sub(threads_before) <= 8,
        "{stats:?}, {threads}"
    );
    let closed = sockets.iter().filter(|s| closed_by_server(s, Duration::from_millis(50))).count();
    assert_eq!(closed, 52);

    // Waves of sockets, while a client works: the threads stay bounded, the client is served.
    let mut client = connect_retrying(&server.url(), Duration::from_secs(5));
    let mut most_threads = 0;
    for wave in 0..5 {
        let more = open_idle(server.addr(), 40);
        assert_actions(&client.call_raw(request(&io, &proprio(&io, wave as f32))).unwrap(), &io);
        most_threads = most_threads.max(proc_status("Threads").saturating_sub(threads_before));
        drop(more);
    }
    let stats = server.stats();
    eprintln!("300 sockets in bursts: {stats:?}, at most {most_threads} more threads");
    // At most max_pending + max_clients connection threads, and a few that are ending.
    assert!(most_threads <= 8 + 4 + 4, "{most_threads}");
}

#[test]
fn a_64_mib_array_of_nil_gets_an_error_without_gigabytes() {
    let runner = runner();
    let io = runner.io().clone();
    let server = serve(runner, ServerConfig::default());
    assert_eq!(ServerConfig::default().max_message_bytes, 64 << 20);
    let mut client = Connection::open(&server.url(), None).unwrap();
    // One msgpack array of 64 Mi - 5 nils: 64 MiB on the wire, within --max-message-bytes.
    let n = (64usize << 20) - 5;
    let mut message = Vec::with_capacity(64 << 20);
    message.push(0xdd);
    message.extend_from_slice(&(n as u32).to_be_bytes());
    message.resize(64 << 20, 0xc0);
    // Peak RSS from here (writing 5 to clear_refs resets VmHWM to the current RSS).
    let reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();
    let before = proc_status("VmHWM");
    let start = Instant::now();
    match client.call_raw(message) {
        Err(ServeError::Remote(text)) => {
            assert!(text.contains("array of 67108859 items"), "{text}");
            assert!(!text.contains('\n'));
        }
        other => panic!("expected an error, got {:?}", other.map(|b| b.len())),
    }
    let peak = proc_status("VmHWM");
    eprintln!(
        "64 MiB array of nil: refused in {:?}; peak RSS {} MiB (was {} MiB before it was sent{})",
        start.elapsed(),
        peak >> 10,
        before >> 10,
        if reset { "" } else { ", VmHWM not reset: peak since start" }
    );
    assert!(peak < 1 << 20, "peak RSS {peak} KiB");
    // The server is up, this connection is usable, and a new client is served.
    assert_actions(&client.call_raw(request(&io, &proprio(&io, 0.0))).unwrap(), &io);
    let mut fresh = Connection::open(&server.url(), None).unwrap();
    assert_actions(&fresh.call_raw(request(&io, &proprio(&io, 0.5))).unwrap(), &io);
}

fn expect_error(connection: &mut Connection, message: Vec<u8>, needles: &[&str]) -> String {
    match connection.call_raw(message) {
        Err(ServeError::Remote(text)) => {
            for needle in needles {
                assert!(text.contains(needle), "error `{text}` does not mention `{needle}`");
            }
            assert!(!text.contains('\n'), "not one line: {text:?}");
            text
        }
        other => panic!("expected an error, got {:?}", other.map(|b| b.len())),
    }
}

#[test]
fn a_huge_state_gets_a_one_line_error_not_nan_actions() {
    let runner = runner();
    let io = runner.io().clone();
    // virt-tiny alone answers any state this large with the same finite actions (its proprio
    // token saturates): nothing a robot should run. Other policies overflow to NaN, which the
    // output check catches (next test); the input bound refuses both up front.
    let (front, hand) = (frame(42, 28, 1), frame(42, 28, 2));
    let server = serve(runner, ServerConfig::default());
    let mut client = Connection::open(&server.url(), None).unwrap();
    let huge = vec![3e38; io.history * io.proprio_dim];
    let text = expect_error(&mut client, request(&io, &huge), &["`state`", "3e38", "units"]);
    eprintln!("3e38 state: {text}");
    let mut one = proprio(&io, 0.0)[..io.proprio_dim].to_vec();
    one[2] = -2e6;
    expect_error(&mut client, request(&io, &one), &["`state`", "-2e6"]);
    let bad_box = msgpack::encode(&map(vec![
        ("observation.images.front", u8_array(&[28, 42, 3], &front)),
        ("observation.images.hand", u8_array(&[28, 42, 3], &hand)),
        ("state", f32_array(&[io.proprio_dim], &vec![0.0; io.proprio_dim])),
        (
            "instruction.box",
            Value::Array(vec![Value::F64(0.1), 0.1.into(), Value::F64(1e300), 0.5.into()]),
        ),
    ]));
    expect_error(&mut client, bad_box, &["`instruction.box`", "NaN or infinite"]);
    // The connection stays usable.
    assert_actions(&client.call_raw(request(&io, &proprio(&io, 0.0))).unwrap(), &io);
    assert_eq!(server.stats().bad_requests, 3);
}

/// A policy whose outputs break on a marked state: NaN actions when `state[0] > 1000`,
/// infinite sigma when `state[0] < -1000` (both within the input bound).
fn breaking(runner: Arc<PolicyRunner>) -> Intercept<Arc<PolicyRunner>, ()> {
    Intercept {
        inner: runner,
        state: (),
        call: |inner, (), inputs| {
            let mut out = PolicyBackend::infer(inner, inputs)?;
            for (o, input) in out.iter_mut().zip(inputs) {
                if input.proprio[0] > 1000.0 {
                    o.actions[1] = f32::NAN;
                } else if input.proprio[0] < -1000.0 {
                    o.sigma.as_mut().expect("virt-tiny has sigma")[0] = f32::INFINITY;
                }
            }
            Ok(out)
        },
    }
}

#[test]
fn non_finite_outputs_become_a_one_line_error_for_that_request_only() {
    let runner = runner();
    let io = runner.io().clone();
    let server = serve(Arc::new(breaking(runner)), ServerConfig::default());
    let mut client = Connection::open(&server.url(), None).unwrap();
    let mut state = proprio(&io, 0.0);
    state[0] = 5000.0;
    let text =
        expect_error(&mut client, request(&io, &state), &["actions", "NaN or infinite", "`state`"]);
    eprintln!("NaN actions: {text}");
    state[0] = -5000.0;
    expect_error(&mut client, request(&io, &state), &["sigma", "NaN or infinite"]);
    assert_actions(&client.call_raw(request(&io, &proprio(&io, 0.0))).unwrap(), &io);

    // In one batch with good requests, only the broken one gets the error.
    let url = server.url();
    let handles: Vec<_> = (0..4)
        .map(|c| {
            let (url, io) = (url.clone(), io.clone());
            std::thread::spawn(move || {
                let mut connection = Connection::open(&url, None).unwrap();
                let mut state = proprio(&io, 0.0);
                state[0] = if c == 0 { 5000.0 } else { c as f32 };
                connection.call_raw(request(&io, &state))
            })
        })
        .collect();
    let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    assert!(matches!(&results[0], Err(ServeError::Remote(t)) if t.contains("NaN")));
    for r in &results[1..] {
        assert_actions(r.as_ref().unwrap(), &io);
    }
}
