"""Independent checks of caiac's LeRobot ingest and export, with pyarrow, pandas and Hugging Face
datasets (the readers LeRobotDataset itself uses), not with any caiac code.

Usage:
  check_lerobot.py ingest DATASET TABLE OBS_FEATURES
      DATASET is a LeRobot dataset (v3.0 or v2.1), TABLE the transitions table caiac ingested
      from it, OBS_FEATURES the comma-separated features whose concatenation is the raw
      observation. Every transition must be frame t -> frame t+1 of its episode.
  check_lerobot.py export OUT JOB
      OUT is `caiac export --format lerobot` of the job directory JOB: it must load as LeRobot
      loads a v3.0 dataset (info.json features as datasets.Features, episodes metadata with
      datasets, tasks with pandas), its episode boundaries must hold the job's episodes and
      windows frame for frame, its statistics must be those of the data, one row group per
      episode.
Prints "ok MODE" and exits 0 when every check holds.
"""

import glob
import json
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def fail(what):
    print(f"FAILED: {what}")
    sys.exit(1)


def check(cond, what):
    if not cond:
        fail(what)


def read_table(table_dir):
    """A caiac table, exactly the files its manifest lists."""
    with open(os.path.join(table_dir, "_manifest.json")) as f:
        manifest = json.load(f)
    return pa.concat_tables([pq.read_table(os.path.join(table_dir, e["path"])) for e in manifest["files"]])


def matrix(column):
    """A list column as a 2-D float64 array."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    if pa.types.is_fixed_size_list(column.type):
        flat = column.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
        return flat.reshape(len(column), column.type.list_size)
    return np.array(column.to_pylist(), dtype=np.float64)


def frames_of(dataset):
    """All frames of a LeRobot dataset, by pyarrow, as numpy arrays per column (lists as 2-D
    float64), in episode and frame order; files may differ in list types."""
    files = sorted(glob.glob(os.path.join(dataset, "data", "*", "*.parquet")))
    tables = [pq.read_table(f) for f in files]
    cols = {}
    for name in tables[0].column_names:
        parts = []
        for t in tables:
            c = t.column(name)
            parts.append(matrix(c) if pa.types.is_list(c.type) or pa.types.is_fixed_size_list(c.type) else c.to_numpy())
        cols[name] = np.concatenate(parts)
    order = np.lexsort((cols["frame_index"], cols["episode_index"]))
    return {k: v[order] for k, v in cols.items()}


def check_ingest(dataset, table_dir, obs_features):
    frames = frames_of(dataset)
    table = read_table(table_dir)
    ep_col = frames["episode_index"]
    raw = np.concatenate([frames[f] for f in obs_features], axis=1)
    action = frames["action"]
    reward = frames["next.reward"].astype(np.float64)
    done = frames["next.done"]
    goal = frames.get("observation.desired_goal")
    want = {"obs": [], "next_obs": [], "action": [], "reward": [], "terminated": [], "episode": [], "goal": []}
    for e in np.unique(ep_col):
        idx = np.flatnonzero(ep_col == e)
        want["obs"].append(raw[idx[:-1]])
        want["next_obs"].append(raw[idx[1:]])
        want["action"].append(action[idx[:-1]])
        want["reward"].append(reward[idx[:-1]])
        want["terminated"].append(done[idx[:-1]])
        want["episode"].append(np.full(len(idx) - 1, e))
        if goal is not None:
            want["goal"].append(goal[idx[:-1]])
    for key in ["obs", "next_obs", "action"]:
        got = matrix(table.column(key))
        exp = np.concatenate(want[key]).astype(np.float32).astype(np.float64)
        check(got.shape == exp.shape, f"{key}: shape {got.shape}, expected {exp.shape}")
        check(np.array_equal(got, exp), f"{key}: values differ from the frames")
    check(np.array_equal(table.column("reward").to_numpy(), np.concatenate(want["reward"]).astype(np.float32)),
          "reward is not next.reward of frame t")
    check(np.array_equal(table.column("terminated").to_numpy(), np.concatenate(want["terminated"])),
          "terminated is not next.done of frame t")
    check(np.array_equal(table.column("episode").to_numpy(), np.concatenate(want["episode"])), "episode ids")
    if goal is not None:
        check(np.array_equal(matrix(table.column("desired_goal")), np.concatenate(want["goal"]).astype(np.float64)),
              "desired_goal is not observation.desired_goal of frame t")
    trunc = table.column("truncated").to_numpy()
    ends = np.flatnonzero(np.diff(np.append(table.column("episode").to_numpy(), -1)) != 0)
    check(trunc[ends].all() and trunc.sum() == len(ends), "truncated marks exactly each episode's last transition")
    print(f"{table.num_rows} transitions of {len(np.unique(ep_col))} episodes match the frames")


def hf_features(info):
    """datasets.Features from info.json, as lerobot's get_hf_features_from_features builds them."""
    import datasets
    features = {}
    for key, ft in info["features"].items():
        if ft["dtype"] in ("video", "image"):
            continue
        if list(ft["shape"]) == [1]:
            features[key] = datasets.Value(dtype=ft["dtype"])
        else:
            features[key] = datasets.Sequence(length=ft["shape"][0], feature=datasets.Value(dtype=ft["dtype"]))
    return datasets.Features(features)


def job_episodes(job):
    """The job's real episodes and counterfactual windows, as (kind, id, table rows)."""
    out = []
    for kind, name, key in [("real", "transitions", "episode"), ("counterfactual", "counterfactuals", "window")]:
        path = os.path.join(job, name)
        if not os.path.exists(os.path.join(path, "_manifest.json")):
            continue
        table = read_table(path)
        ids = table.column(key).to_numpy()
        starts = np.flatnonzero(np.diff(np.concatenate([[-1], ids])) != 0)
        ends = np.append(starts[1:], len(ids))
        out.append((kind, table, list(zip(ids[starts], starts, ends))))
    return out


def check_export(out, job):
    import datasets
    import pandas as pd

    with open(os.path.join(out, "meta", "info.json")) as f:
        info = json.load(f)
    check(info["codebase_version"] == "v3.0", "codebase_version")
    features = hf_features(info)
    data_files = sorted(glob.glob(os.path.join(out, "data", "*", "*.parquet")))
    # As lerobot's load_nested_dataset: one memory-mapped Dataset over every data file.
    hf = datasets.Dataset.from_parquet(data_files, features=features)
    check(len(hf) == info["total_frames"], f"{len(hf)} frames, info.json says {info['total_frames']}")
    episodes = datasets.Dataset.from_parquet(sorted(glob.glob(os.path.join(out, "meta", "episodes", "*", "*.parquet"))))
    episodes = episodes.select_columns([k for k in episodes.features if not k.startswith("stats/")])
    check(len(episodes) == info["total_episodes"], "total_episodes")
    tasks = pd.read_parquet(os.path.join(out, "meta", "tasks.parquet"))
    check(tasks.index.name == "task" and list(tasks.columns) == ["task_index"], f"tasks.parquet as pandas reads it: {tasks}")
    task = tasks.index[0]
    check(int(tasks.loc[task, "task_index"]) == 0, "the task's index")

    obs_features = info["caiac"]["observation_features"]
    table = hf.with_format("numpy")
    frame_obs = np.concatenate([np.asarray(table[k], dtype=np.float64).reshape(len(hf), -1) for k in obs_features], axis=1)
    frame_action = np.asarray(table["action"], dtype=np.float64)
    frame_ep = np.asarray(table["episode_index"])
    frame_idx = np.asarray(table["frame_index"])
    frame_reward = np.asarray(table["next.reward"], dtype=np.float64)
    frame_term = np.asarray(table["next.terminated"])
    frame_trunc = np.asarray(table["next.truncated"])

    # Episode boundaries from the episodes metadata hold the job's episodes, frame for frame.
    i = 0
    for kind, tab, spans in job_episodes(job):
        obs, nobs = matrix(tab.column("obs")), matrix(tab.column("next_obs"))
        act, rew = matrix(tab.column("action")), tab.column("reward").to_numpy().astype(np.float64)
        term, trunc = tab.column("terminated").to_numpy(), tab.column("truncated").to_numpy()
        for ident, s, e in spans:
            if i >= len(episodes):
                break
            ep = episodes[i]
            if ep["caiac/kind"] != kind:
                continue  # windows thinned by --max-windows are not exported
            if kind == "counterfactual" and ep["caiac/window"] != ident:
                continue
            a, b = ep["dataset_from_index"], ep["dataset_to_index"]
            check(b - a == e - s + 1 == ep["length"], f"episode {i}: {b - a} frames for {e - s} transitions")
            check((frame_ep[a:b] == ep["episode_index"]).all(), f"episode {i}: episode_index inside its range")
            check((frame_idx[a:b] == np.arange(b - a)).all(), f"episode {i}: frame_index 0..{b - a}")
            want = np.vstack([obs[s:s + 1], nobs[s:e]])
            check(np.array_equal(frame_obs[a:b], want), f"episode {i} ({kind} {ident}): observations")
            check(np.array_equal(frame_action[a:b - 1], act[s:e]), f"episode {i}: actions")
            check((frame_action[b - 1] == 0).all(), f"episode {i}: the last frame's action is zero")
            check(np.array_equal(frame_reward[a:b - 1], rew[s:e]), f"episode {i}: rewards")
            check(np.array_equal(frame_term[a:b - 1], term[s:e]) and np.array_equal(frame_trunc[a:b - 1], trunc[s:e]),
                  f"episode {i}: flags")
            if kind == "real":
                check(ep["caiac/base_episode"] == ident, f"episode {i}: caiac/base_episode")
            else:
                swapped = tab.column("swapped_entities")[s].as_py()
                check(ep["caiac/swapped_entities"] == swapped, f"episode {i}: swapped entities")
                check(ep["caiac/donor_episode"] == tab.column("donor_episode")[s].as_py(), f"episode {i}: donors")
            i += 1
    check(i == len(episodes), f"{i} of {len(episodes)} exported episodes found in the job's tables")

    # Statistics: meta/stats.json over all frames, and the per-episode ones.
    with open(os.path.join(out, "meta", "stats.json")) as f:
        stats = json.load(f)
    for key in ["action", "next.reward"] + obs_features:
        values = np.asarray(table[key], dtype=np.float64).reshape(len(hf), -1)
        for stat, fn in [("mean", np.mean), ("std", np.std), ("min", np.min), ("max", np.max)]:
            got = np.asarray(stats[key][stat])
            check(np.allclose(got, fn(values, axis=0), rtol=1e-6, atol=1e-6), f"stats.json {key} {stat}")
        check(stats[key]["count"] == [len(hf)], f"stats.json {key} count")
        check(np.allclose(stats[key]["q50"], np.quantile(values, 0.5, axis=0), rtol=1e-6, atol=1e-6), f"{key} q50")
    full = pq.read_table(sorted(glob.glob(os.path.join(out, "meta", "episodes", "*", "*.parquet")))[0])
    a, b = full["dataset_from_index"][0].as_py(), full["dataset_to_index"][0].as_py()
    first = np.asarray(table["action"][a:b], dtype=np.float64)
    check(np.allclose(full["stats/action/mean"][0].as_py(), first.mean(axis=0), rtol=1e-6, atol=1e-6), "episode stats")

    # One row group per episode.
    per_file = {}
    for c, f in zip(full["data/chunk_index"].to_pylist(), full["data/file_index"].to_pylist()):
        per_file[(c, f)] = per_file.get((c, f), 0) + 1
    for (c, f), n in per_file.items():
        path = os.path.join(out, "data", f"chunk-{c:03d}", f"file-{f:03d}.parquet")
        check(pq.ParquetFile(path).num_row_groups == n, f"{path}: one row group per episode")
    print(f"{len(episodes)} episodes, {len(hf)} frames load as LeRobot loads them")


mode = sys.argv[1]
if mode == "ingest":
    check_ingest(sys.argv[2], sys.argv[3], sys.argv[4].split(","))
elif mode == "export":
    check_export(sys.argv[2], sys.argv[3])
else:
    fail(f"unknown mode {mode}")
print(f"ok {mode}")
