"""Interop check, run by hand: LeRobot 0.6.1's LeRobotDataset loads what `vip collect` writes.

    source /work/venv-lerobot/lerobot-env.sh     # lerobot 0.6.1 (see tests/interop/README.md)
    vip collect --task stack_boxes --episodes 3 --out /tmp/vip_video --storage video
    vip collect --task stack_boxes --episodes 3 --out /tmp/vip_image --storage image
    python tests/interop/lerobot_load.py /tmp/vip_video /tmp/vip_image
    python tests/interop/lerobot_load.py DATASET        # one dataset, e.g. one `vip teleop` saved

Checks, for both datasets: frame count and episodes, task strings (not integers), state and
action values equal to the parquet, padding flags of an action chunk at an episode's end;
and that video frames match the PNG-stored frames of the same seeds within codec error.
Prints one JSON object last.
"""

import json
import sys

import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.lerobot_dataset import LeRobotDataset

CHUNK = 20


def load(root, backend):
    info = json.load(open(f"{root}/meta/info.json"))
    fps = info["fps"]
    deltas = {"action": [k / fps for k in range(CHUNK)]}
    kwargs = {"delta_timestamps": deltas}
    if backend:
        kwargs["video_backend"] = backend
    return LeRobotDataset("local/vip", root=root, **kwargs), info


def check_one(root, backend):
    ds, info = load(root, backend)
    table = pq.read_table(f"{root}/data/chunk-000/file-000.parquet").to_pandas()
    report = {"root": root, "frames": len(ds), "episodes": ds.num_episodes}
    assert len(ds) == info["total_frames"], (len(ds), info["total_frames"])
    assert ds.num_episodes == info["total_episodes"]
    tasks = set()
    for i in [0, len(ds) // 2, len(ds) - 1]:
        item = ds[i]
        assert isinstance(item["task"], str), f"task is {type(item['task'])}"
        tasks.add(item["task"])
        state = np.asarray(table["observation.state"][i], dtype=np.float32)
        assert np.array_equal(item["observation.state"].numpy(), state), "state differs"
        action0 = np.asarray(table["action"][i], dtype=np.float32)
        assert np.array_equal(item["action"][0].numpy(), action0), "action differs"
        for cam in ["front", "left", "right", "hand"]:
            img = item[f"observation.images.{cam}"]
            assert tuple(img.shape) == (3, info["features"][f"observation.images.{cam}"]["shape"][0],
                                        info["features"][f"observation.images.{cam}"]["shape"][1]), img.shape
    last = ds[len(ds) - 1]
    pad = last["action_is_pad"].numpy()
    assert not pad[0] and pad[1:].all(), f"padding at the last frame: {pad}"
    first_of_last_ep = ds.meta.episodes[ds.num_episodes - 1]["dataset_from_index"]
    pad2 = ds[first_of_last_ep]["action_is_pad"].numpy()
    assert not pad2.any(), "no padding at an episode's start"
    report["tasks_seen"] = sorted(tasks)
    return ds, report


def main():
    if len(sys.argv) == 2:
        # One dataset (e.g. what `vip teleop` saved): the checks above with each video backend.
        results = {}
        for backend in ["pyav", "torchcodec"]:
            _, results[f"video_{backend}"] = check_one(sys.argv[1], backend)
        results["ok"] = True
        print(json.dumps(results))
        return
    video_root, image_root = sys.argv[1], sys.argv[2]
    results = {}
    for backend in ["pyav", "torchcodec"]:
        try:
            dv, rv = check_one(video_root, backend)
            results[f"video_{backend}"] = rv
        except Exception as e:  # report every backend
            results[f"video_{backend}"] = {"error": repr(e)}
    di, ri = check_one(image_root, None)
    results["image"] = ri
    dv, _ = load(video_root, "pyav")
    errs = []
    for i in range(0, len(di), max(1, len(di) // 25)):
        a, b = dv[i], di[i]
        for cam in ["front", "left", "right", "hand"]:
            k = f"observation.images.{cam}"
            errs.append(float((a[k] - b[k]).abs().mean()) * 255.0)
    results["video_vs_png_mean_abs_error_255"] = {"mean": float(np.mean(errs)), "max": float(np.max(errs))}
    assert np.mean(errs) < 3.0, "video frames differ from PNG frames beyond codec error"
    results["ok"] = all("error" not in v for k, v in results.items() if isinstance(v, dict) and k.startswith("video_"))
    print(json.dumps(results))


if __name__ == "__main__":
    main()
