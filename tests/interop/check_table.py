"""Independent check of a caiac transitions table with pyarrow and polars.

Usage: check_table.py TABLE_DIR SOURCE FORMAT OBS_DIM ACTION_DIM GOAL_DIM

Reads the table's Parquet files with pyarrow (via _manifest.json) and with polars (a glob over
the directory), and re-derives the expected transitions from the raw SOURCE with h5py/numpy,
independently of the Rust reader: dims, row counts, episode structure and every value.
Prints "N passed, 0 failed" and exits 0 when all checks hold.
"""

import glob
import json
import os
import sys

import h5py
import numpy as np
import polars as pl
import pyarrow.parquet as pq

table_dir, source, fmt = sys.argv[1], sys.argv[2], sys.argv[3]
obs_dim, act_dim, goal_dim = (int(x) for x in sys.argv[4:7])
checks = 0


def check(cond, what):
    global checks
    if not cond:
        print(f"FAILED: {what}")
        print("0 passed, 1 failed")
        sys.exit(1)
    checks += 1


def expected_from_source():
    """(obs, action, next_obs, reward, episode) as numpy arrays, per the documented rules."""
    if fmt == "d4rl":
        with h5py.File(source, "r") as f:
            o = f["observations"][:, :obs_dim].astype(np.float32)
            a = f["actions"][:].astype(np.float32)
            r = f["rewards"][:].astype(np.float32)
            term = f["terminals"][:].astype(bool)
            tout = f["timeouts"][:].astype(bool) if "timeouts" in f else np.zeros_like(term)
            no = f["next_observations"][:, :obs_dim].astype(np.float32) if "next_observations" in f else None
        ends = list(np.flatnonzero(term | tout))
        if not ends or ends[-1] != len(r) - 1:
            ends.append(len(r) - 1)
        rows, start = [], 0
        for e, end in enumerate(ends):
            idx = np.arange(start, end + 1) if no is not None else np.arange(start, end)
            rows.append((e, idx))
            start = end + 1
        cat = np.concatenate([i for _, i in rows])
        ep = np.concatenate([np.full(len(i), e) for e, i in rows])
        nxt = no[cat] if no is not None else o[cat + 1]
        return o[cat], a[cat], nxt, r[cat], ep
    if fmt == "minari":
        out = {k: [] for k in ("o", "a", "n", "r", "e")}
        with h5py.File(os.path.join(source, "data", "main_data.hdf5"), "r") as f:
            names = sorted((k for k in f if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
            for name in names:
                g = f[name]
                obs = g["observations"]
                obs = obs["observation"][:] if isinstance(obs, h5py.Group) else obs[:]
                obs = obs[:, :obs_dim].astype(np.float32)
                t = g["actions"].shape[0]
                out["o"].append(obs[:t]); out["n"].append(obs[1:t + 1])
                out["a"].append(g["actions"][:].astype(np.float32)); out["r"].append(g["rewards"][:].astype(np.float32))
                out["e"].append(np.full(t, int(name.split("_")[1])))
        return tuple(np.concatenate(out[k]) for k in ("o", "a", "n", "r", "e"))
    if fmt == "npz":
        z = np.load(source)
        o, u = z["o"].astype(np.float32), z["u"].astype(np.float32)
        n, t1, _ = o.shape
        ag, g = z["ag"].astype(np.float32), z["g"].astype(np.float32)
        dist = np.linalg.norm((ag[:, 1:] - g).reshape(n, t1 - 1, -1, 3).astype(np.float64), axis=-1)
        rew = np.where((dist <= 0.05).all(-1), 0.0, -1.0).astype(np.float32)
        return (o[:, :-1, :obs_dim].reshape(-1, obs_dim), u.reshape(-1, act_dim), o[:, 1:, :obs_dim].reshape(-1, obs_dim),
                rew.reshape(-1), np.repeat(np.arange(n), t1 - 1))
    raise SystemExit(f"unknown format {fmt}")


manifest = json.load(open(os.path.join(table_dir, "_manifest.json")))
files = [os.path.join(table_dir, f["path"]) for f in manifest["files"]]

# pyarrow: read via the manifest, check schema, metadata and values.
tbl = pq.ParquetDataset(files).read()
check(tbl.num_rows == manifest["rows"], f"pyarrow rows {tbl.num_rows} == manifest {manifest['rows']}")
meta = {k.decode(): v.decode() for k, v in (tbl.schema.metadata or {}).items()}
check(meta.get("caiac.table") == "transitions", f"table metadata: {meta}")
check(meta.get("caiac.schema_version") == "1", "schema version 1")
for f in files:
    kv = pq.read_metadata(f).metadata
    check(b"caiac.env.hash" in kv, f"{f}: parquet key-value metadata has caiac.env.hash")
    check(pq.read_metadata(f).row_group(0).column(0).compression == "ZSTD", f"{f}: zstd compressed")
check(tbl.schema.field("obs").type.list_size == obs_dim, "obs list size")
check(tbl.schema.field("action").type.list_size == act_dim, "action list size")
if goal_dim:
    check(tbl.schema.field("desired_goal").type.list_size == goal_dim, "goal list size")
obs = np.asarray(tbl.column("obs").combine_chunks().flatten()).reshape(-1, obs_dim)
act = np.asarray(tbl.column("action").combine_chunks().flatten()).reshape(-1, act_dim)
nxt = np.asarray(tbl.column("next_obs").combine_chunks().flatten()).reshape(-1, obs_dim)
rew = tbl.column("reward").to_numpy()
ep = tbl.column("episode").to_numpy()

e_obs, e_act, e_nxt, e_rew, e_ep = expected_from_source()
check(len(e_obs) == tbl.num_rows, f"rows {tbl.num_rows} == expected {len(e_obs)}")
check(np.array_equal(obs, e_obs), "obs values")
check(np.array_equal(act, e_act), "action values")
check(np.array_equal(nxt, e_nxt), "next_obs values")
check(np.array_equal(rew, e_rew), "reward values")
check(np.array_equal(ep, e_ep), "episode ids")

# polars: an independent reader over the directory.
df = pl.read_parquet(glob.glob(os.path.join(table_dir, "*.parquet")))
df = df.sort(["episode", "t"])
check(df.height == manifest["rows"], f"polars rows {df.height}")
check(df.schema["obs"] == pl.Array(pl.Float32, obs_dim), f"polars obs type {df.schema['obs']}")
check(np.array_equal(df["obs"].to_numpy(), e_obs), "polars obs values")
check(np.array_equal(df["action"].to_numpy(), e_act), "polars action values")
per_ep = df.group_by("episode").agg(pl.len().alias("n"), pl.col("t").max().alias("tmax")).sort("episode")
check((per_ep["tmax"] + 1 == per_ep["n"]).all(), "t contiguous per episode")
check(per_ep.height == manifest["episodes"], "episode count")

# The table directory itself, as users point pyarrow at it: the manifest's leading underscore
# makes pyarrow's dataset discovery skip it. (polars' directory reader refuses a directory
# holding any file that is not .parquet, so polars users pass the glob `dir/*.parquet`, as
# above.)
whole = pq.read_table(table_dir)
check(whole.num_rows == manifest["rows"], f"pq.read_table(dir) rows {whole.num_rows}")
print(f"{checks} passed, 0 failed")
