"""Independent checks of caiac's export in Minari's Arrow storage, from Python (pyarrow, minari).

  check_minari_arrow.py export ENV EXPORT_DIR JOB_DIR
      `minari.MinariDataset` loads the export; every episode directory holds one Arrow IPC file
      of one record batch with minari's columns and types; what minari returns equals what
      pyarrow reads (observations, actions, rewards, flags, the padding row dropped); real
      episodes equal the transitions table and counterfactual episodes their window in the
      counterfactuals table (observations, actions, rewards, flags); each episode's
      metadata.json carries its provenance under `caiac`.
Prints one line and exits non-zero on the first failure.
"""

import json
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from check_minari import CANONICAL, TASKS, close, rows_by, table  # noqa: E402


def fail(message):
    sys.exit(f"FAIL {message}")


def flat(value, env):
    """A dict goal as one array (the declared tasks in order), or the array itself."""
    if isinstance(value, dict):
        return np.concatenate([value[k] for k in TASKS[env]], axis=-1)
    return value


def check_file(path, action_dim):
    """The episode file's layout as minari writes it: one batch, minari's columns and types."""
    reader = ipc.open_file(path)
    if reader.num_record_batches != 1:
        fail(f"{path}: {reader.num_record_batches} record batches, minari reads one per episode")
    schema = reader.schema
    if schema.names != ["observations", "actions", "rewards", "terminations", "truncations"]:
        fail(f"{path}: columns {schema.names}")
    if schema.field("actions").type != pa.list_(pa.float32(), action_dim):
        fail(f"{path}: actions type {schema.field('actions').type}")
    if schema.field("rewards").type != pa.float64() or schema.field("terminations").type != pa.bool_():
        fail(f"{path}: rewards/terminations types {schema.field('rewards').type}, {schema.field('terminations').type}")
    batch = reader.get_batch(0)
    last = batch.num_rows - 1
    for name in ["actions", "rewards", "terminations", "truncations"]:
        pad = batch.column(name)[last].as_py()
        if pad not in (0.0, False, [0.0] * action_dim):
            fail(f"{path}: {name}'s padding row is {pad}")
    return batch


def check_export(env, out, job):
    import minari

    meta = json.load(open(os.path.join(out, "data", "metadata.json")))
    ds = minari.MinariDataset(os.path.join(out, "data"))
    real = table(os.path.join(job, "transitions"))
    cf_path = os.path.join(job, "counterfactuals")
    cf = table(cf_path) if os.path.exists(os.path.join(cf_path, "_manifest.json")) else None
    real_rows = list(rows_by(real, "episode").values())
    # The windows exported (all, or --max-windows of them), found by their recorded window id.
    cf_windows = rows_by(cf, "window") if cf is not None else {}
    n_real, n_cf = len(real_rows), meta["caiac"]["counterfactual_episodes"]
    dirs = [d for d in os.listdir(os.path.join(out, "data")) if d.isdigit()]
    if meta["data_format"] != "arrow" or ds.total_episodes != n_real + n_cf or len(dirs) != n_real + n_cf:
        fail(f"episodes: {ds.total_episodes} loaded, {len(dirs)} directories, tables hold {n_real} + {n_cf}")
    if n_cf == len(cf_windows) and ds.total_steps != len(real["episode"]) + (len(cf["episode"]) if cf else 0):
        fail(f"total_steps {ds.total_steps}")
    action_dim = len(real["action"][0])
    to_canon = CANONICAL.get(env, lambda o: o)
    metadata = ds.storage.get_episode_metadata(range(ds.total_episodes))
    for i, (episode, m) in enumerate(zip(ds.iterate_episodes(), metadata)):
        batch = check_file(os.path.join(out, "data", str(i), "part-0.arrow"), action_dim).to_pydict()
        # What minari returns is what the file holds (less the padding row).
        obs = episode.observations
        raw = batch["observations"]
        if isinstance(obs, dict):
            close(obs["observation"], [r["observation"] for r in raw], f"episode {i} observation vs pyarrow")
            for g in ["achieved_goal", "desired_goal"]:
                stored = [r[g] for r in raw]
                stored = [np.concatenate([s[k] for k in TASKS[env]]) for s in stored] if env in TASKS else stored
                close(flat(obs[g], env), stored, f"episode {i} {g} vs pyarrow")
            obs = obs["observation"]
        else:
            close(obs, raw, f"episode {i} observations vs pyarrow")
        close(episode.actions, batch["actions"][:-1], f"episode {i} actions vs pyarrow")
        close(episode.rewards, batch["rewards"][:-1], f"episode {i} rewards vs pyarrow")
        # ... and equals the job's tables, with the provenance in the episode's metadata.
        kind = "real" if i < n_real else "counterfactual"
        p = m.get("caiac", {})
        if kind == "counterfactual" and p.get("window") not in cf_windows:
            fail(f"episode {i}: window {p.get('window')} is not in the counterfactuals table")
        src, rows = (real, real_rows[i]) if kind == "real" else (cf, cf_windows[p["window"]])
        if m["id"] != i or m["total_steps"] != len(rows) or p.get("kind") != kind or p.get("episode") != src["episode"][rows[0]]:
            fail(f"episode {i} metadata {m}")
        if kind == "counterfactual":
            want = {k: src[k][rows[0]] for k in ["window", "t", "copy"]}
            if {k: p.get(k) for k in want} != want or p.get("swapped_entities") != src["swapped_entities"][rows[0]]:
                fail(f"episode {i} provenance {p}, the table says {want}")
            if len(p["donor_episode"]) != len(p["swapped_entities"]) or len(p["donor_t"]) != len(p["donor_episode"]):
                fail(f"episode {i} donors {p}")
        close(to_canon(obs)[0], src["obs"][rows[0]], f"episode {i} first obs")
        close(to_canon(obs)[1:], np.array([src["next_obs"][r] for r in rows]), f"episode {i} next_obs")
        close(episode.actions, np.array([src["action"][r] for r in rows]), f"episode {i} actions")
        close(episode.rewards, np.array([src["reward"][r] for r in rows]), f"episode {i} rewards")
        if list(episode.terminations) != [src["terminated"][r] for r in rows]:
            fail(f"episode {i} terminations")
        if list(episode.truncations) != [src["truncated"][r] for r in rows]:
            fail(f"episode {i} truncations")
    print(f"ok export-arrow {env}: {n_real} real and {n_cf} counterfactual episodes load with minari {minari.__version__}")


if __name__ == "__main__":
    mode, env, a, b = sys.argv[1:5]
    {"export": check_export}[mode](env, a, b)
