"""Drive `vip serve` with PyPI's openpi-client, unchanged (drop-in for an openpi server).

Set-up (Python 3.11: openpi-client 0.1.2 imports `typing_extensions` without declaring it):

    python3 -m venv /tmp/venv-openpi
    /tmp/venv-openpi/bin/pip install openpi-client==0.1.2 typing_extensions
    target/release/vip nn init --preset virt-tiny --out /tmp/tiny.safetensors   # or a trained checkpoint
    target/release/vip serve --checkpoint /tmp/tiny.safetensors --token s3cret &
    /tmp/venv-openpi/bin/python examples/openpi_client_example.py --port 8000 --token s3cret

The request is built from the server's metadata alone: its camera keys, the state shape and the
instruction forms. Images may be any size (the server resizes); here they are 640x480.
"""

import argparse
import time

import numpy as np
from openpi_client import websocket_client_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--token", default=None, help="the server's --token (sent as `Authorization: Api-Key ...`)")
    parser.add_argument("--steps", type=int, default=5)
    args = parser.parse_args()

    policy = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port, api_key=args.token)
    meta = policy.get_server_metadata()
    print("server:", meta["server"], "| policy:", meta["policy"]["kind"], "| rate:", meta["control_rate_hz"], "Hz")
    print("observation keys:", {k: (v["shape"], v["dtype"]) for k, v in meta["observation"].items()})
    print("instruction:", meta["instruction"]["mode"], "forms", meta["instruction"]["forms"], "crop camera", meta["instruction"]["crop_camera"])
    print("action shape:", meta["action"]["shape"])

    rng = np.random.default_rng(0)
    state_shape = meta["observation"]["state"]["shape"]
    for step in range(args.steps):
        obs = {}
        for key, entry in meta["observation"].items():
            if entry["dtype"] == "uint8":  # a camera: HWC uint8, any size
                obs[key] = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
        obs["state"] = np.zeros(state_shape, dtype=np.float32)  # [history, proprio_dim], oldest first
        # The target object's box on the crop camera, normalised x1, y1, x2, y2.
        obs["instruction.box"] = np.array([0.40, 0.35, 0.55, 0.50], dtype=np.float32)
        start = time.monotonic()
        result = policy.infer(obs)
        took = (time.monotonic() - start) * 1e3
        actions = result["actions"]
        print(
            f"step {step}: actions {actions.dtype} {list(actions.shape)} first row {np.array2string(actions[0], precision=3)} "
            f"stage {result.get('stage')} sigma[0] {result['sigma'][0]:.3f} "
            f"round trip {took:.1f} ms, server infer {result['server_timing']['infer_ms']:.1f} ms"
        )

    # A bad request raises RuntimeError with the server's one-line reason; the connection stays usable.
    try:
        policy.infer({"state": np.zeros(state_shape, dtype=np.float32)})
    except RuntimeError as error:
        print("bad request ->", str(error).splitlines()[-1])
    result = policy.infer(obs)
    print("after the error, actions", list(result["actions"].shape))


if __name__ == "__main__":
    main()
