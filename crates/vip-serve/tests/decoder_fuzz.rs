//! The request decoder never panics: thousands of random byte strings and of random
//! mutations of a valid message are each either a checked request or an error.

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vip_nn::policy::PolicyIo;
use vip_serve::msgpack::{self, f32_array, map, u8_array};
use vip_serve::protocol::parse_request;

fn valid_message(io: &PolicyIo) -> Vec<u8> {
    msgpack::encode(&map(vec![
        ("observation.images.front", u8_array(&[6, 5, 3], &[7; 90])),
        ("observation.images.hand", u8_array(&[4, 4, 3], &[9; 48])),
        (
            "state",
            f32_array(&[io.history, io.proprio_dim], &vec![0.5; io.history * io.proprio_dim]),
        ),
        ("instruction.box", f32_array(&[4], &[0.1, 0.2, 0.6, 0.7])),
        ("instruction.expand", f32_array(&[], &[1.5])),
    ]))
}

#[test]
fn random_and_mutated_messages_never_panic() {
    let (io, spec) = (PolicyIo::tiny(), common::spec());
    let valid = valid_message(&io);
    let parsed = parse_request(&valid, &io, &spec).expect("the unmutated message is valid");
    assert_eq!(parsed.cameras[0].width, 5);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (mut ok, mut err) = (0, 0);
    for case in 0..20_000 {
        let bytes: Vec<u8> = if case % 4 == 0 {
            (0..rng.gen_range(0..64)).map(|_| rng.gen()).collect()
        } else {
            let mut m = valid.clone();
            for _ in 0..rng.gen_range(1..4) {
                match rng.gen_range(0..4) {
                    0 => {
                        let i = rng.gen_range(0..m.len());
                        m[i] = rng.gen();
                    }
                    1 => m.truncate(rng.gen_range(0..m.len())),
                    2 => {
                        let i = rng.gen_range(0..=m.len());
                        m.insert(i, rng.gen());
                    }
                    _ => {
                        // Header bytes that claim huge lengths (array32, map32, bin32).
                        let i = rng.gen_range(0..m.len());
                        let tag = [0xdd, 0xdf, 0xc6][rng.gen_range(0..3)];
                        m.splice(i..i, [tag, 0xff, 0xff, 0xff, 0xf0]);
                    }
                }
                if m.is_empty() {
                    break;
                }
            }
            m
        };
        match parse_request(&bytes, &io, &spec) {
            Ok(_) => ok += 1,
            Err(_) => err += 1,
        }
    }
    // Mutations of pixel bytes keep the message valid, the rest mostly break it.
    assert!(ok > 100 && err > 10_000, "ok {ok}, err {err}");
}
