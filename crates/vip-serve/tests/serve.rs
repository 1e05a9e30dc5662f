//! End-to-end tests of the policy server with a tiny VIRT on loopback.

mod common;

use std::io::Write;
use std::net::TcpStream;
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use common::*;
use rmpv::{Value, ValueRef};
use vip_nn::preprocess::{ImageRef, InstructionInput};
use vip_nn::runner::{PolicyBackend, PolicyRunner, RunnerInput};
use vip_serve::msgpack::{self, f32_array, get, map, u8_array};
use vip_serve::{Connection, RemoteBackend, ServeError, ServerConfig};

fn inputs<'a>(
    front: &'a [u8],
    hand: &'a [u8],
    small: &'a [u8],
    runner: &PolicyRunner,
) -> Vec<RunnerInput<'a>> {
    let io = runner.io();
    let f = ImageRef::new(front, 64, 48).unwrap();
    let h = ImageRef::new(hand, 42, 28).unwrap();
    let s = ImageRef::new(small, 20, 20).unwrap();
    let crop = |p: f32, image: ImageRef<'a>, bbox: [f32; 4], expand: f32| RunnerInput {
        cameras: vec![f, h],
        proprio: proprio(io, p),
        instruction: InstructionInput::Crop { image, bbox, expand },
    };
    vec![
        // The crop camera's own image: sent as a box, cropped on the server.
        crop(0.0, f, [0.3, 0.2, 0.5, 0.6], 1.5),
        // Another camera: sent as a box with `instruction.camera`.
        crop(1.0, h, [0.1, 0.1, 0.4, 0.5], 2.0),
        // An image that is no camera: cropped by the client, sent as an image with its box.
        crop(0.5, s, [0.2, 0.3, 0.6, 0.9], 1.2),
        RunnerInput {
            cameras: vec![h, f],
            proprio: proprio(io, -1.0),
            instruction: InstructionInput::Image { image: s, bbox: [0.0, 0.0, 1.0, 1.0] },
        },
        RunnerInput {
            cameras: vec![f, f],
            proprio: proprio(io, 2.0),
            instruction: InstructionInput::Blank,
        },
    ]
}

#[test]
fn remote_answers_match_the_local_runner() {
    let runner = runner();
    let server = serve(runner.clone(), ServerConfig::default());
    let remote = RemoteBackend::connect(&server.url(), None).unwrap();
    assert_eq!(remote.kind(), "virt");
    assert_eq!((remote.stages(), runner.stages()), (3, 3), "virt-tiny's stage head");
    assert_eq!(remote.io(), runner.io());
    assert_eq!(remote.spec(), runner.spec());
    let (front, hand, small) = (frame(64, 48, 1), frame(42, 28, 2), frame(20, 20, 3));
    assert_eq!(remote.spec().source_size, Some((64, 48)));
    let batch = inputs(&front, &hand, &small, &runner);
    let remote_out = remote.infer(&batch).unwrap();
    for (input, got) in batch.iter().zip(&remote_out) {
        let local = runner.infer(std::slice::from_ref(input)).unwrap();
        assert!(got.sigma.is_some() && got.stage.is_some(), "virt-tiny has sigma and a stage head");
        assert_close(got, &local[0]);
    }
    // Different inputs give different actions (the comparison above is not vacuous).
    assert_ne!(remote_out[0].actions, remote_out[1].actions);
    assert_eq!(server.stats().requests, 5);
}

#[test]
fn metadata_tells_a_client_how_to_build_a_request() {
    let runner = runner();
    let server = serve(runner.clone(), ServerConfig { max_batch: 5, ..ServerConfig::default() });
    let (mut socket, _) = tungstenite::connect(server.url()).unwrap();
    let bytes = match socket.read().unwrap() {
        tungstenite::Message::Binary(b) => b,
        other => panic!("metadata must be a binary frame, got {other:?}"),
    };
    let meta = msgpack::decode(&bytes).unwrap();
    let text = |v: Option<&ValueRef>| v.and_then(msgpack::text_of).map(str::to_string);
    let shape = |v: &ValueRef| -> Vec<i64> {
        get(v, "shape")
            .unwrap()
            .as_array()
            .unwrap()
            .iter()
            .map(|d| msgpack::number(d).unwrap() as i64)
            .collect()
    };
    assert_eq!(text(get(&meta, "policy").and_then(|p| get(p, "kind"))).as_deref(), Some("virt"));
    let stages = get(&meta, "policy").and_then(|p| get(p, "stages")).and_then(msgpack::number);
    assert_eq!(stages, Some(3.0));
    let obs = get(&meta, "observation").unwrap();
    let keys: Vec<String> = msgpack::entries(obs)
        .unwrap()
        .iter()
        .map(|(k, _)| msgpack::text_of(k).unwrap().to_string())
        .collect();
    assert_eq!(keys, ["observation.images.front", "observation.images.hand", "state"]);
    let front = get(obs, "observation.images.front").unwrap();
    assert_eq!(shape(front), [-1, -1, 3]);
    assert_eq!(text(get(front, "dtype")).as_deref(), Some("uint8"));
    let state = get(obs, "state").unwrap();
    assert_eq!(shape(state), [runner.io().history as i64, runner.io().proprio_dim as i64]);
    assert_eq!(text(get(state, "dtype")).as_deref(), Some("float32"));
    let action = get(&meta, "action").unwrap();
    assert_eq!(shape(action), [runner.io().chunk as i64, runner.io().action_dim as i64]);
    assert_eq!(get(&meta, "control_rate_hz").and_then(msgpack::number), Some(30.0));
    let instruction = get(&meta, "instruction").unwrap();
    assert_eq!(text(get(instruction, "mode")).as_deref(), Some("crop"));
    assert_eq!(text(get(instruction, "crop_camera")).as_deref(), Some("observation.images.front"));
    let texts = |v: &ValueRef, key: &str| -> Vec<String> {
        let array = get(v, key).unwrap().as_array().unwrap();
        array.iter().map(|f| msgpack::text_of(f).unwrap().to_string()).collect()
    };
    assert_eq!(texts(instruction, "forms"), ["box", "image", "blank"]);
    let outputs = texts(&meta, "outputs");
    assert!(outputs.contains(&"sigma".to_string()) && outputs.contains(&"stage".to_string()));
    assert_eq!(
        get(&meta, "limits").and_then(|l| get(l, "max_batch")).and_then(|v| v.as_u64()),
        Some(5)
    );
}

/// A request built by hand, as a Python client would (str keys, `[proprio_dim]` state).
fn python_style_request(runner: &PolicyRunner, state_offset: f32) -> Vec<u8> {
    let io = runner.io();
    let current: Vec<f32> = (0..io.proprio_dim).map(|i| state_offset + i as f32).collect();
    msgpack::encode(&map(vec![
        ("observation.images.front", u8_array(&[48, 64, 3], &frame(64, 48, 9))),
        ("observation.images.hand", u8_array(&[28, 42, 3], &frame(42, 28, 8))),
        ("state", f32_array(&[io.proprio_dim], &current)),
        ("instruction.box", f32_array(&[2, 4], &[0.2, 0.2, 0.4, 0.5, -1.0, -1.0, -1.0, -1.0])),
    ]))
}

#[test]
fn hand_made_requests_match_the_runner_and_current_state_fills_the_history() {
    let runner = runner();
    let server = serve(runner.clone(), ServerConfig::default());
    let mut connection = Connection::open(&server.url(), None).unwrap();
    let reply = connection.call_raw(python_style_request(&runner, 0.5)).unwrap();
    let (got, timing) = vip_serve::protocol::parse_reply(&reply, runner.io()).unwrap();
    assert_eq!(timing.batch_size, 1);
    let io = runner.io();
    let (front, hand) = (frame(64, 48, 9), frame(42, 28, 8));
    let (f, h) = (ImageRef::new(&front, 64, 48).unwrap(), ImageRef::new(&hand, 42, 28).unwrap());
    let current: Vec<f32> = (0..io.proprio_dim).map(|i| 0.5 + i as f32).collect();
    // The local answer for both cameras, the current state repeated over the history, and
    // this crop of this camera.
    let local = |image, bbox| {
        let proprio = current.iter().copied().cycle().take(io.history * io.proprio_dim).collect();
        let instruction = InstructionInput::Crop { image, bbox, expand: 1.5 };
        runner.infer(&[RunnerInput { cameras: vec![f, h], proprio, instruction }]).unwrap()
    };
    assert_close(&got, &local(f, [0.2, 0.2, 0.4, 0.5])[0]);
    // The reply carries openpi's keys: numpy arrays with bin keys, server_timing.
    let value = msgpack::decode(&reply).unwrap();
    let actions = get(&value, "actions").unwrap();
    assert!(msgpack::entries(actions)
        .unwrap()
        .iter()
        .any(|(k, _)| matches!(k, ValueRef::Binary(b) if *b == b"__ndarray__")));
    assert!(get(&value, "server_timing").and_then(|t| get(t, "infer_ms")).is_some());

    // Per-camera boxes where the crop camera does not see the target: the first camera that
    // does is cropped (as the evaluator's `choose_crop`).
    let mut entries = vec![
        ("observation.images.front", u8_array(&[48, 64, 3], &front)),
        ("observation.images.hand", u8_array(&[28, 42, 3], &hand)),
        ("state", f32_array(&[io.proprio_dim], &current)),
        ("instruction.box", f32_array(&[2, 4], &[-1.0, -1.0, -1.0, -1.0, 0.5, 0.4, 0.8, 0.9])),
    ];
    let (got, _) = vip_serve::protocol::parse_reply(
        &connection.call_raw(msgpack::encode(&map(entries.clone()))).unwrap(),
        io,
    )
    .unwrap();
    assert_close(&got, &local(h, [0.5, 0.4, 0.8, 0.9])[0]);
    entries[3] = ("instruction.box", f32_array(&[2, 4], &[-1.0; 8]));
    match connection.call_raw(msgpack::encode(&map(entries))) {
        Err(ServeError::Remote(text)) => assert!(text.contains("visible in no camera"), "{text}"),
        other => panic!("expected an error, got {:?}", other.map(|b| b.len())),
    }
}

#[test]
fn concurrent_clients_are_batched_and_each_gets_its_own_answer() {
    let runner = runner();
    let recording = Arc::new(recording(runner.clone(), Duration::from_millis(300)));
    let server = serve(recording.clone(), ServerConfig { max_batch: 8, ..ServerConfig::default() });
    let clients = 6;
    let barrier = Arc::new(Barrier::new(clients));
    let handles: Vec<_> = (0..clients)
        .map(|c| {
            let (url, barrier, runner) = (server.url(), barrier.clone(), runner.clone());
            std::thread::spawn(move || {
                let mut connection = Connection::open(&url, None).unwrap();
                barrier.wait();
                // Each client has its own state, so a mixed-up reply would show.
                let reply = connection.call_raw(python_style_request(&runner, c as f32)).unwrap();
                vip_serve::protocol::parse_reply(&reply, runner.io()).unwrap()
            })
        })
        .collect();
    let replies: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    for (c, (got, _)) in replies.iter().enumerate() {
        let mut conn = Connection::open(&server.url(), None).unwrap();
        let alone = vip_serve::protocol::parse_reply(
            &conn.call_raw(python_style_request(&runner, c as f32)).unwrap(),
            runner.io(),
        )
        .unwrap()
        .0;
        assert_close(got, &alone);
    }
    let batches = recording.state.0.lock().unwrap().clone();
    // batches[0] is the warm-up; then the 6 concurrent requests, then 6 answered alone.
    let concurrent: Vec<usize> = batches[1..batches.len() - clients].to_vec();
    assert_eq!(concurrent.iter().sum::<usize>(), clients);
    assert!(
        concurrent.len() < clients && concurrent.iter().any(|&b| b > 1),
        "no batching happened: {concurrent:?}"
    );
    assert!(replies.iter().any(|(_, t)| t.batch_size > 1));
}

fn expect_error(connection: &mut Connection, message: Vec<u8>, needle: &str) {
    match connection.call_raw(message) {
        Err(ServeError::Remote(text)) => {
            assert!(text.contains(needle), "error `{text}` does not mention `{needle}`")
        }
        other => panic!("expected an error about `{needle}`, got {:?}", other.map(|b| b.len())),
    }
}

#[test]
fn bad_input_gets_an_error_and_the_server_keeps_serving() {
    let runner = runner();
    let io = runner.io().clone();
    let server = serve(
        runner.clone(),
        ServerConfig { max_message_bytes: 64 * 1024, ..ServerConfig::default() },
    );
    let mut c = Connection::open(&server.url(), None).unwrap();
    let good = |extra: Vec<(&str, Value)>, drop: &[&str]| {
        let mut entries = vec![
            ("observation.images.front", u8_array(&[28, 42, 3], &frame(42, 28, 1))),
            ("observation.images.hand", u8_array(&[28, 42, 3], &frame(42, 28, 2))),
            ("state", f32_array(&[io.history, io.proprio_dim], &proprio(&io, 0.0))),
            ("instruction.box", f32_array(&[4], &[0.2, 0.2, 0.5, 0.5])),
        ];
        entries.retain(|(k, _)| !drop.contains(k));
        for (k, v) in extra {
            entries.retain(|(e, _)| *e != k);
            entries.push((k, v));
        }
        msgpack::encode(&map(entries))
    };
    expect_error(&mut c, b"\xdd\xff\xff\xff\xff\x01".to_vec(), "not a MessagePack message");
    expect_error(&mut c, b"\x01 garbage".to_vec(), "stray bytes");
    expect_error(&mut c, msgpack::encode(&Value::from(3)), "must be a map");
    expect_error(
        &mut c,
        good(vec![], &["observation.images.hand"]),
        "missing camera `observation.images.hand`",
    );
    expect_error(
        &mut c,
        good(vec![("observation.images.left", u8_array(&[2, 2, 3], &[0; 12]))], &[]),
        "unknown camera `observation.images.left`",
    );
    expect_error(
        &mut c,
        good(vec![("prompt", Value::from("pick the red box"))], &[]),
        "unknown key `prompt`",
    );
    expect_error(
        &mut c,
        good(vec![("observation.images.front", u8_array(&[3, 28, 42], &frame(42, 28, 1)))], &[]),
        "expected [height, width, 3]",
    );
    expect_error(
        &mut c,
        good(vec![("observation.images.front", f32_array(&[2, 2, 3], &[0.0; 12]))], &[]),
        "dtype float32, expected uint8",
    );
    expect_error(
        &mut c,
        good(vec![("state", f32_array(&[5], &[0.0; 5]))], &[]),
        "`state` has shape [5]",
    );
    expect_error(
        &mut c,
        good(vec![("state", f32_array(&[io.proprio_dim], &vec![f32::NAN; io.proprio_dim]))], &[]),
        "NaN",
    );
    expect_error(&mut c, good(vec![], &["state"]), "missing `state`");
    expect_error(&mut c, good(vec![], &["instruction.box"]), "missing instruction");
    expect_error(
        &mut c,
        good(vec![("instruction.box", f32_array(&[4], &[0.5, 0.5, 0.2, 0.2]))], &[]),
        "not a visible box",
    );
    expect_error(
        &mut c,
        good(vec![("instruction.box", f32_array(&[3], &[0.5, 0.5, 0.2]))], &[]),
        "expected [4]",
    );
    expect_error(
        &mut c,
        good(vec![("instruction.camera", Value::from("left"))], &[]),
        "unknown camera `left`",
    );
    let lying = msgpack::ndarray_value(msgpack::DType::U8, &[100, 100, 3], vec![0; 10]);
    expect_error(&mut c, good(vec![("observation.images.front", lying)], &[]), "needs 30000 bytes");
    assert!(
        c.call_raw(good(vec![], &[])).is_ok(),
        "the connection stays usable after bad requests"
    );

    // A text frame is refused, politely.
    let (mut raw, _) = tungstenite::connect(server.url()).unwrap();
    let _metadata = raw.read().unwrap();
    raw.send(tungstenite::Message::text("{\"state\": [1, 2]}")).unwrap();
    assert!(
        matches!(raw.read().unwrap(), tungstenite::Message::Text(t) if t.contains("binary MessagePack"))
    );

    // An oversized message: an error, then a clean close of that connection only.
    let mut big = Connection::open(&server.url(), None).unwrap();
    expect_error(
        &mut big,
        good(
            vec![("observation.images.front", u8_array(&[200, 200, 3], &frame(200, 200, 1)))],
            &[],
        ),
        "max-message-bytes",
    );
    assert!(big.call_raw(good(vec![], &[])).is_err(), "the oversized connection is closed");

    // A client that connected but never speaks, and one that never reads its replies, stall no one.
    let mut mute = TcpStream::connect(server.addr()).unwrap();
    mute.write_all(b"GET / HTTP/1.1\r\n").unwrap();
    let (mut deaf, _) = tungstenite::connect(server.url()).unwrap();
    for _ in 0..3 {
        deaf.send(tungstenite::Message::binary(good(vec![], &[]))).unwrap();
    }
    let start = Instant::now();
    for _ in 0..3 {
        assert!(c.call_raw(good(vec![], &[])).is_ok());
    }
    assert!(start.elapsed() < Duration::from_secs(10));
    let stats = server.stats();
    assert!(stats.bad_requests >= 16, "{stats:?}");
    drop(mute);
    // A fresh connection still works.
    assert!(Connection::open(&server.url(), None).unwrap().call_raw(good(vec![], &[])).is_ok());
}

#[test]
fn a_text_policy_takes_openpis_prompt_and_nothing_else() {
    let runner = text_runner();
    let io = runner.io().clone();
    let server = serve(runner.clone(), ServerConfig::default());
    let remote = RemoteBackend::connect(&server.url(), None).unwrap();
    let (front, hand) = (frame(64, 48, 1), frame(42, 28, 2));
    let (f, h) = (ImageRef::new(&front, 64, 48).unwrap(), ImageRef::new(&hand, 42, 28).unwrap());
    let ask = |words| RunnerInput {
        cameras: vec![f, h],
        proprio: proprio(&io, 0.0),
        instruction: InstructionInput::Prompt(words),
    };
    let batch = [ask("put the red box in the container"), ask("put the blue box in the container")];
    let got = remote.infer(&batch).unwrap();
    for (input, got) in batch.iter().zip(&got) {
        assert_close(got, &runner.infer(std::slice::from_ref(input)).unwrap()[0]);
    }
    assert_ne!(got[0].actions, got[1].actions, "the words change the actions");
    let mut c = Connection::open(&server.url(), None).unwrap();
    let message = |extra: Vec<(&str, Value)>| {
        let mut entries = vec![
            ("observation.images.front", u8_array(&[28, 42, 3], &frame(42, 28, 1))),
            ("observation.images.hand", u8_array(&[28, 42, 3], &frame(42, 28, 2))),
            ("state", f32_array(&[io.history, io.proprio_dim], &proprio(&io, 0.0))),
        ];
        entries.extend(extra);
        msgpack::encode(&map(entries))
    };
    expect_error(&mut c, message(vec![]), "missing `prompt`");
    expect_error(
        &mut c,
        message(vec![("instruction.box", f32_array(&[4], &[0.2, 0.2, 0.5, 0.5]))]),
        "this policy is text-instructed; send `prompt`",
    );
    expect_error(&mut c, message(vec![("prompt", Value::from(3))]), "`prompt` must be a string");
    let reply =
        c.call_raw(message(vec![("prompt", Value::from("put the red box in the container"))]));
    assert!(reply.is_ok(), "a prompt alone is a whole request");
    let long =
        "put the red box in the container, carefully, without touching the others ".repeat(3);
    assert!(long.len() > 200);
    assert!(
        c.call_raw(message(vec![("prompt", Value::from(long.as_str()))])).is_ok(),
        "a long prompt"
    );
    let too_long = "x".repeat(vip_serve::protocol::MAX_PROMPT_BYTES + 1);
    expect_error(&mut c, message(vec![("prompt", Value::from(too_long.as_str()))]), "at most 4096");
    // A vision policy's runner refuses words, and a text policy's refuses a box.
    let vision = common::runner();
    let err = vision.infer(&[ask("put the red box in the container")]).unwrap_err().to_string();
    assert!(err.contains("vision-instructed"), "{err}");
    let boxed = RunnerInput {
        instruction: InstructionInput::Crop { image: f, bbox: [0.2, 0.2, 0.5, 0.5], expand: 1.5 },
        ..ask("")
    };
    let err = runner.infer(&[boxed]).unwrap_err().to_string();
    assert!(err.contains("text-instructed"), "{err}");
}

#[test]
fn a_token_is_required_when_set() {
    let runner = runner();
    let server = serve(
        runner.clone(),
        ServerConfig { token: Some("s3cret".into()), ..ServerConfig::default() },
    );
    for token in [None, Some("wrong")] {
        match RemoteBackend::connect(&server.url(), token) {
            Err(ServeError::Remote(text)) => assert!(text.contains("401"), "{text}"),
            Err(e) => panic!("unexpected error {e}"),
            Ok(_) => panic!("connected with token {token:?}"),
        }
    }
    assert!(RemoteBackend::connect(&server.url(), Some("s3cret")).is_ok());
    // openpi-client's `api_key` header form.
    use tungstenite::client::IntoClientRequest;
    let mut request = server.url().into_client_request().unwrap();
    request.headers_mut().insert("authorization", "Api-Key s3cret".parse().unwrap());
    assert!(tungstenite::connect(request).is_ok());
    assert_eq!(server.stats().refused, 2);
}
