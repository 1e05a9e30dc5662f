# vip: the two commands of the README, and the set-up both depend on.
#   make demo   the main job (what exists so far), sized for 2 CPU cores
#   make test   set-up, then every test
SHELL := /bin/bash
CARGO ?= cargo
OUT ?= out/demo
VIP := target/release/vip

.PHONY: setup build demo test bench clean-demo

setup:
	@./scripts/setup.sh

build: setup
	$(CARGO) build --release --locked -p vip

demo: build
	@./scripts/demo.sh "$(VIP)" "$(OUT)"

test: setup
	$(CARGO) test --release --locked --workspace

bench: build
	$(VIP) sim bench --json

clean-demo:
	rm -rf "$(OUT)"
