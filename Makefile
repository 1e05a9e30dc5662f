# vip: the two commands of the README, and the set-up both depend on.
#   make demo   the main job (collect, flows, pre-train, fine-tune, evaluate, report), sized for 2 CPU cores
#   make test   set-up, then every test
SHELL := /bin/bash
CARGO ?= cargo
OUT ?= out/demo
VIP := target/release/vip

.PHONY: setup setup-onnx setup-encoder build demo test lint test-onnx bench clean-demo

setup:
	@./scripts/setup.sh

# Optional: ONNX Runtime for `--features onnx` (the CoTracker3 ONNX tracker).
setup-onnx: setup
	@./scripts/setup.sh --onnx

# Optional: ViT-S/14 encoder weights for the paper-size specs (scripts/fetch-encoder.sh says what
# they are: not the official DINOv2), converted and checked against ONNX Runtime.
setup-encoder: build
	@./scripts/fetch-encoder.sh "$(VIP)"

# With the wgpu backend (`--device wgpu`; the default stays the CPU), and the workspace's feature
# set, so the build shares its compiled dependencies with `make test`'s.
build: setup
	$(CARGO) build --release --locked --workspace --features vip/wgpu

demo: build
	@./scripts/demo.sh "$(VIP)" "$(OUT)"

# One test at a time: burn's random stream is process-wide, so model tests that seed it must not
# interleave (the suites are small; most of the time is one sequential overfit test). Built with
# the wgpu backend, so crates/vip/tests/wgpu.rs checks it against the CPU on Mesa's lavapipe (a
# software Vulkan adapter from `make setup`); every other test runs on the CPU as without it.
test: setup
	$(CARGO) test --release --locked --workspace --features vip/wgpu -- --test-threads=1

# The format and lint gate CI runs before the tests: rustfmt (rustfmt.toml) and clippy, warnings
# as errors, over every crate and target with the features `make test` builds.
lint: setup
	$(CARGO) fmt --all --check
	$(CARGO) clippy --release --locked --workspace --all-targets --features vip/wgpu -- -D warnings

# The ONNX tracker and detector against hand-made models (tests/fixtures/gen_*_onnx.py).
test-onnx: setup-onnx
	$(CARGO) test --release --locked --workspace --features vip/onnx --test onnx --test detect_onnx

bench: build
	$(VIP) sim bench --json

clean-demo:
	rm -rf "$(OUT)"
