"""Independent checks of caiac's Minari support, from Python (h5py, pyarrow, minari).

  check_minari.py ingest ENV RAW_DATASET_DIR TRANSITIONS_TABLE_DIR
      The ingested table's canonical observations equal the raw dataset's observations mapped
      with this file's own statement of the layout (not caiac's code), episode by episode.
  check_minari.py export ENV EXPORT_DIR JOB_DIR
      `minari.MinariDataset` loads the export; real episodes equal the transitions table and
      counterfactual episodes the counterfactuals table (actions, rewards, flags, goals, and
      observations mapped back to the canonical layout); derived dims equal their recomputation;
      the file's layout is Minari's key for key.
Prints one line per check and exits non-zero on the first failure.
"""

import json
import os
import sys

import h5py
import numpy as np
import pyarrow.parquet as pq


def fetch_to_canonical(o):
    """FetchPush-v4's 25 dims -> agent (grip pos, fingers, grip velp, finger vel) then object
    (pos, rot, own velp = relative + grip velp, velr)."""
    return np.concatenate([o[..., 0:3], o[..., 9:11], o[..., 20:23], o[..., 23:25],
                           o[..., 3:6], o[..., 11:14], o[..., 14:17] + o[..., 20:23], o[..., 17:20]], axis=-1)


def kitchen_to_canonical(o):
    parts = [o[..., 0:18]]
    for qp, qv in [((18, 20), (39, 41)), ((20, 22), (41, 43)), ((22, 24), (43, 45)), ((24, 26), (45, 47)),
                   ((26, 28), (47, 49)), ((28, 29), (49, 50)), ((29, 31), (50, 52)), ((31, 32), (52, 53)),
                   ((32, 39), (53, 59))]:
        parts += [o[..., qp[0]:qp[1]], o[..., qv[0]:qv[1]]]
    return np.concatenate(parts, axis=-1)


CANONICAL = {"fetch-push": fetch_to_canonical, "fetch-pick-and-place": fetch_to_canonical,
             "kitchen-minari": kitchen_to_canonical}
TASKS = {"kitchen-minari": ["microwave", "kettle", "light switch", "slide cabinet"]}
# FrankaKitchen-v1's tasks in the order of its OBS_ELEMENT_INDICES: a spec named
# `kitchen-minari[task,...]` (another dataset's tasks) orders its goal this way.
KITCHEN_TASKS = ["bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet", "microwave",
                 "kettle"]


def split_env(env):
    """`kitchen-minari[a,b]` -> ("kitchen-minari", [a, b] in FrankaKitchen-v1's order)."""
    if "[" not in env:
        return env, TASKS.get(env)
    base, rest = env.split("[", 1)
    tasks = rest.rstrip("]").split(",")
    return base, [t for t in KITCHEN_TASKS if t in tasks]


def goals(group, env):
    """A dict goal as one array: the declared tasks in order, or the plain dataset."""
    if isinstance(group, h5py.Dataset):
        return group[()]
    return np.concatenate([group[k][()] for k in split_env(env)[1]], axis=-1)


def table(path):
    manifest = json.load(open(os.path.join(path, "_manifest.json")))
    return pq.ParquetDataset([os.path.join(path, f["path"]) for f in manifest["files"]]).read().to_pydict()


def close(a, b, what, atol=1e-5):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or not np.allclose(a, b, atol=atol, rtol=1e-5):
        diff = np.max(np.abs(a - b)) if a.shape == b.shape else f"shapes {a.shape} vs {b.shape}"
        sys.exit(f"FAIL {what}: {diff}")


def rows_by(t, key):
    out = {}
    for i, k in enumerate(t[key]):
        out.setdefault(k, []).append(i)
    return out


def check_ingest(env, raw, tdir):
    f = h5py.File(os.path.join(raw, "data", "main_data.hdf5"), "r")
    t = table(tdir)
    episodes = rows_by(t, "episode")
    to_canon = CANONICAL[split_env(env)[0]]
    for name in sorted(f.keys(), key=lambda n: int(n.split("_")[1])):
        ep = int(name.split("_")[1])
        g = f[name]
        rows = episodes[ep]
        o = to_canon(g["observations/observation"][()])
        close(np.array([t["obs"][r] for r in rows]), o[:-1], f"{name} obs")
        close(np.array([t["next_obs"][r] for r in rows]), o[1:], f"{name} next_obs")
        close(np.array([t["action"][r] for r in rows]), g["actions"][()], f"{name} actions")
        close(np.array([t["reward"][r] for r in rows]), g["rewards"][()], f"{name} rewards")
        dg = goals(g["observations/desired_goal"], env)
        close(np.array([t["desired_goal"][r] for r in rows]), dg[:-1], f"{name} desired_goal")
        ag = goals(g["observations/achieved_goal"], env)
        close(np.array([t["achieved_goal"][r] for r in rows]), ag[:-1], f"{name} achieved_goal")
    print(f"ok ingest {env}: {len(f.keys())} episodes match {raw}")


def check_export(env, out, job):
    import minari

    meta = json.load(open(os.path.join(out, "data", "metadata.json")))
    ds = minari.MinariDataset(os.path.join(out, "data"))
    real = table(os.path.join(job, "transitions"))
    cf_path = os.path.join(job, "counterfactuals")
    cf = table(cf_path) if os.path.exists(os.path.join(cf_path, "_manifest.json")) else None
    n_real = len(rows_by(real, "episode"))
    n_cf = len(rows_by(cf, "window")) if cf is not None else 0
    if ds.total_episodes != n_real + n_cf or meta["caiac"]["real_episodes"] != n_real:
        sys.exit(f"FAIL episodes: {ds.total_episodes} loaded, tables hold {n_real} + {n_cf}")
    if ds.total_steps != len(real["episode"]) + (len(cf["episode"]) if cf else 0):
        sys.exit(f"FAIL total_steps {ds.total_steps}")
    f = h5py.File(os.path.join(out, "data", "main_data.hdf5"), "r")
    # Minari's layout, key for key, on the first episode.
    g = f["episode_0"]
    want = {"actions", "rewards", "terminations", "truncations", "observations", "infos"}
    if set(g.keys()) != want or g["terminations"].dtype != np.bool_ or g.attrs["id"] != 0:
        sys.exit(f"FAIL layout: {sorted(g.keys())}, terminations {g['terminations'].dtype}")
    to_canon = CANONICAL[env]
    real_rows = list(rows_by(real, "episode").values())
    cf_rows = list(rows_by(cf, "window").values()) if cf is not None else []
    attrs = ds.storage.get_episode_metadata(range(ds.total_episodes))
    for i, (episode, m) in enumerate(zip(ds.iterate_episodes(), attrs)):
        kind = "real" if i < n_real else "counterfactual"
        src, rows = (real, real_rows[i]) if kind == "real" else (cf, cf_rows[i - n_real])
        if m["caiac_kind"] != kind or m["caiac_episode"] != src["episode"][rows[0]]:
            sys.exit(f"FAIL episode {i} provenance {m}")
        if kind == "counterfactual" and m["caiac_window"] != src["window"][rows[0]]:
            sys.exit(f"FAIL episode {i} window {m}")
        obs = episode.observations["observation"]
        if env.startswith("fetch"):
            close(obs[:, 6:9], obs[:, 3:6] - obs[:, 0:3], f"episode {i} object_rel_pos recomputed")
        o = to_canon(obs)
        close(o[:-1][0], src["obs"][rows[0]], f"episode {i} first obs")
        close(o[1:], np.array([src["next_obs"][r] for r in rows]), f"episode {i} next_obs")
        close(episode.actions, np.array([src["action"][r] for r in rows]), f"episode {i} actions")
        close(episode.rewards, np.array([src["reward"][r] for r in rows]), f"episode {i} rewards")
        if list(episode.truncations) != [src["truncated"][r] for r in rows]:
            sys.exit(f"FAIL episode {i} truncations")
        ag = episode.observations["achieved_goal"]
        ag = np.concatenate([ag[k] for k in TASKS[env]], axis=-1) if isinstance(ag, dict) else ag
        close(ag[1:], np.array([src["next_achieved_goal"][r] for r in rows]), f"episode {i} achieved_goal")
    print(f"ok export {env}: {n_real} real and {n_cf} counterfactual episodes load with minari {minari.__version__}")


if __name__ == "__main__":
    mode, env, a, b = sys.argv[1:5]
    if mode == "ingest" and "[" in env:
        manifest = json.load(open(os.path.join(b, "_manifest.json")))
        if manifest["metadata"]["caiac.env.name"] != env:
            sys.exit(f"FAIL the table records env spec {manifest['metadata']['caiac.env.name']}, expected {env}")
    {"ingest": check_ingest, "export": check_export}[mode](env, a, b)
