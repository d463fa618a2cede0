"""The zoo's datasets made again and held against the sha256 each one was pinned to.

The catalog makes a dataset from the zoo's policies; this module sits above both (it makes
every dataset of a zoo env through the catalog and reads the digests the zoo ships beside its
manifest), so that neither of the two has to import the other back.
"""

from __future__ import annotations

import json
from pathlib import Path

from a2pr_core.data.factory import catalog, zoo
from a2pr_core.data.paths import atomic_path

#: The file beside a zoo env's manifest that holds each of its datasets' ``arrays_sha256``.
DATASETS_FILE = "datasets.json"


def rebuild_datasets(
    envs: list[str] | None = None,
    *,
    size: int | None = None,
    data_dir: Path | None = None,
    record: bool = False,
    root: Path | None = None,
    progress: bool = False,
) -> list[dict]:
    """Make every dataset of each shipped zoo env (``envs``, default: all trained) and compare
    each one's ``arrays_sha256`` with the digest recorded in ``zoo/<env>/datasets.json``;
    ``record`` writes the digests instead. ``size`` shrinks every dataset (tests, quick checks;
    medium-replay is at most its replay's length). One row per dataset: name, path, sha256,
    recorded (the recorded digest or None) and match."""
    envs = envs or [row["env"] for row in zoo.list_zoo(root) if row["trained"]]
    rows = []
    for env in envs:
        manifest = zoo.load_manifest(env, root)
        digests_path = (root or zoo.ZOO_ROOT) / env / DATASETS_FILE
        recorded = {} if record or not digests_path.exists() else json.loads(digests_path.read_text())["datasets"]
        for kind in catalog.KINDS:
            name = f"{env}-{kind}"
            n = size
            if n is not None and kind == "medium-replay" and "medium_replay" in manifest:
                n = min(n, int(manifest["medium_replay"]["rows"]))
            path = catalog.make_dataset(name, size=n, data_dir=data_dir, progress=progress)
            digest = catalog.arrays_sha256(catalog.read_hdf5(path))
            key = name if n is None else f"{name}-n{n}"
            want = recorded.get(key, {}).get("sha256")
            rows.append({"name": key, "path": str(path), "sha256": digest, "recorded": want, "match": want == digest})
        if record:
            payload = {
                "env": env,
                "zoo_sha256": manifest["sha256"],
                "datasets": {r["name"]: {"sha256": r["sha256"]} for r in rows if r["name"].startswith(f"{env}-")},
            }
            with atomic_path(digests_path) as tmp:
                tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")
    return rows
