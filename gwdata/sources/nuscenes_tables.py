"""nuScenes v1.0 tables, official splits and CAN bus files, read without importing nuscenes-devkit.

Importing the devkit costs ~1.5 s of CPU warm and ~6 s cold (it pulls in scikit-learn, matplotlib and
scipy.stats) before a single table is read, and its constructor also needs every map mask PNG, which a
conversion never reads. This module reads the JSON tables the converter uses and adds the links the devkit's
reverse index adds (``sample['data']``, ``sample['anns']``, an annotation's ``category_name``, a sample_data's
``channel`` and ``sensor_modality``) in the devkit's order; tests/test_nuscenes.py checks them against the
devkit on the fixture. Rows that point nowhere are dropped before linking and reported with the scene they
belong to, so only that scene fails.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import re

from ..errors import BadInput, GwdataError

TABLES = ("category", "instance", "sensor", "calibrated_sensor", "ego_pose", "log", "scene", "sample",
          "sample_data", "sample_annotation")

# Scenes the CAN expansion has no data for (format sheet §7; the devkit's NuScenesCanBus refuses them too).
NO_CAN_SCENES = frozenset(list(range(161, 169)) + list(range(170, 177)) + list(range(309, 315)))
SCENE_NAME = re.compile(r"^scene-\d{4}$")


class Tables:
    """The loaded tables: one list of records per name in :data:`TABLES`, :meth:`get` by token.

    ``problems``: [(scene_token or None, message)] for the rows dropped because they point nowhere.
    """

    def __init__(self, dataroot, version: str):
        self.dataroot, self.version = str(dataroot), str(version)
        self.root = os.path.join(self.dataroot, self.version)
        for name in TABLES:
            setattr(self, name, self._load(name))
        self._index = {name: self._token_index(name) for name in TABLES}
        self.problems = self._drop_dangling()
        self._index["sample_annotation"] = self._token_index("sample_annotation")
        self._index["sample_data"] = self._token_index("sample_data")
        self._link()

    def path(self, table: str) -> str:
        return os.path.join(self.root, f"{table}.json")

    def get(self, table: str, token):
        """The record of ``table`` with ``token``; KeyError when there is none."""
        return getattr(self, table)[self._index[table][token]]

    def _load(self, name: str) -> list:
        path = self.path(name)
        try:
            with open(path, "rb") as f:
                rows = json.load(f)
        except FileNotFoundError:
            raise BadInput("table is missing", path) from None
        except (ValueError, UnicodeDecodeError) as e:
            raise BadInput(f"table is not valid JSON ({e})", path) from None
        if not isinstance(rows, list):
            raise BadInput("table is not a JSON list of records", path)
        bad = next((i for i, r in enumerate(rows) if not isinstance(r, dict)), None)
        if bad is not None:
            raise BadInput(f"record {bad} is not a JSON object", path)
        return rows

    def _token_index(self, name: str) -> dict:
        rows = getattr(self, name)
        index = {}
        for i, r in enumerate(rows):
            tok = r.get("token")
            if tok is None and name not in ("sample_data", "sample_annotation"):  # those two: dropped below
                raise BadInput(f"record {i} has no token", self.path(name))
            index[tok] = i
        return index

    def _drop_dangling(self) -> list:
        """Remove annotation and sample_data rows whose links point nowhere; [(scene_token or None, message)]."""
        idx, problems = self._index, []

        def scene_of(sample_token):
            i = idx["sample"].get(sample_token)
            return None if i is None else self.sample[i].get("scene_token")

        kept = []
        for r in self.sample_annotation:
            i = idx["instance"].get(r.get("instance_token"))
            inst = None if i is None else self.instance[i]
            if "token" not in r:
                problems.append((None, f"{self.path('sample_annotation')}: a record has no token"))
            elif r.get("sample_token") not in idx["sample"]:
                problems.append((None, f"{self.path('sample_annotation')}: record {r['token']} points to sample "
                                       f"{r.get('sample_token')!r}, which does not exist"))
            elif inst is None:
                problems.append((scene_of(r["sample_token"]), f"{self.path('sample_annotation')}: record "
                                 f"{r['token']} points to instance {r.get('instance_token')!r}, which does not exist"))
            elif inst.get("category_token") not in idx["category"]:
                problems.append((scene_of(r["sample_token"]), f"{self.path('instance')}: record {inst['token']} "
                                 f"points to category {inst.get('category_token')!r}, which does not exist"))
            else:
                kept.append(r)
        self.sample_annotation = kept

        kept = []
        for r in self.sample_data:
            i = idx["calibrated_sensor"].get(r.get("calibrated_sensor_token"))
            cs = None if i is None else self.calibrated_sensor[i]
            scene = scene_of(r.get("sample_token"))
            if "token" not in r:
                problems.append((scene, f"{self.path('sample_data')}: a record has no token"))
            elif cs is None:
                problems.append((scene, f"{self.path('sample_data')}: record {r['token']} points to "
                                        f"calibrated_sensor {r.get('calibrated_sensor_token')!r}, which does not exist"))
            elif cs.get("sensor_token") not in idx["sensor"]:
                problems.append((scene, f"{self.path('calibrated_sensor')}: record {cs['token']} points to sensor "
                                        f"{cs.get('sensor_token')!r}, which does not exist"))
            elif r.get("is_key_frame") and r.get("sample_token") not in idx["sample"]:
                problems.append((None, f"{self.path('sample_data')}: keyframe {r['token']} points to sample "
                                       f"{r.get('sample_token')!r}, which does not exist"))
            else:
                kept.append(r)
        self.sample_data = kept
        return problems

    def _link(self):
        """The devkit's reverse index, in its order (the rows are checked by _drop_dangling)."""
        for ann in self.sample_annotation:
            inst = self.get("instance", ann["instance_token"])
            ann["category_name"] = self.get("category", inst["category_token"])["name"]
        for sd in self.sample_data:
            sensor = self.get("sensor", self.get("calibrated_sensor", sd["calibrated_sensor_token"])["sensor_token"])
            sd["sensor_modality"], sd["channel"] = sensor["modality"], sensor["channel"]
        for s in self.sample:
            s["data"], s["anns"] = {}, []
        for sd in self.sample_data:
            if sd["is_key_frame"]:
                self.get("sample", sd["sample_token"])["data"][sd["channel"]] = sd["token"]
        for ann in self.sample_annotation:
            self.get("sample", ann["sample_token"])["anns"].append(ann["token"])


def load_tables(dataroot, version: str) -> Tables:
    """The tables of ``<dataroot>/<version>``; a missing folder is a GwdataError listing the versions found."""
    table_root = os.path.join(str(dataroot), version)
    if not os.path.isdir(table_root):
        found = sorted(n for n in os.listdir(dataroot) if n.startswith("v1.0-")
                       and os.path.isdir(os.path.join(dataroot, n))) if os.path.isdir(dataroot) else []
        raise GwdataError(f"no table folder for version {version} (found: {', '.join(found) or 'none'})", table_root)
    try:
        return Tables(dataroot, version)
    except (KeyError, TypeError) as e:  # a linked field missing or of the wrong type
        raise GwdataError(f"cannot index the tables ({type(e).__name__}: {e})", table_root) from None


# ---------------------------------------------------------------------------------------------- splits

_SPLITS = None


def official_splits() -> dict:
    """{split name: frozenset of scene names} of nuscenes-devkit's ``nuscenes.utils.splits``.

    The lists are the devkit's: its splits.py is read as data through ``ast`` (list literals, and lists built
    from earlier ones with ``+``, ``set``, ``sorted`` and ``list``, as ``train`` is) rather than imported,
    because importing any ``nuscenes`` submodule first imports the whole devkit. Should the file hold anything
    else, the module is imported after all.
    """
    global _SPLITS
    if _SPLITS is None:
        names = ("train", "val", "test", "mini_train", "mini_val", "train_detect", "train_track")
        found = {}
        spec = importlib.util.find_spec("nuscenes")  # a top-level package: located, not imported
        path = os.path.join(spec.submodule_search_locations[0], "utils", "splits.py") if spec else None
        try:
            with open(path, encoding="utf-8") as f:
                tree = ast.parse(f.read())
            for node in tree.body:
                if isinstance(node, ast.Assign) and len(node.targets) == 1 and \
                        isinstance(node.targets[0], ast.Name) and node.targets[0].id in names:
                    value = _list_value(node.value, found)
                    if all(isinstance(v, str) for v in value):
                        found[node.targets[0].id] = list(value)
        except (OSError, TypeError, SyntaxError, ValueError, KeyError):
            found = {}
        if set(found) != set(names):
            from nuscenes.utils import splits
            found = {n: frozenset(getattr(splits, n)) for n in names}
        _SPLITS = {k: frozenset(v) for k, v in found.items()}
    return _SPLITS


def _list_value(node, env: dict) -> list:
    """The members of a list expression of splits.py (a literal, a name bound earlier, a + b, or list/set/sorted
    of one of those), in no particular order. Anything else is a ValueError."""
    if isinstance(node, ast.Name):
        return list(env[node.id])
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        return _list_value(node.left, env) + _list_value(node.right, env)
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("list", "set", "sorted") \
            and len(node.args) == 1 and not node.keywords:
        return _list_value(node.args[0], env)  # order and repeats do not matter: the splits become sets
    value = ast.literal_eval(node)
    if not isinstance(value, (list, tuple)):
        raise ValueError("not a list")
    return list(value)


# ---------------------------------------------------------------------------------------------- CAN bus

def can_messages(can_root, scene: str, message: str):
    """The message list of ``<can_root>/can_bus/<scene>_<message>.json``, or (None, reason) when the scene has
    none; returns (list, None) otherwise. A present file that is not a JSON list of objects is BadInput."""
    path = os.path.join(str(can_root), "can_bus", f"{scene}_{message}.json")
    if not SCENE_NAME.match(scene):
        return None, f"scene name {scene!r} is not scene-NNNN, the CAN bus files cannot be looked up"
    if int(scene[-4:]) in NO_CAN_SCENES:
        return None, f"{scene} has no CAN bus data (a known gap of the CAN expansion)"
    try:
        with open(path, "rb") as f:
            msgs = json.load(f)
    except FileNotFoundError:
        return None, f"no CAN {message} messages ({path} is absent)"
    except (ValueError, UnicodeDecodeError) as e:
        raise BadInput(f"CAN bus file is not valid JSON ({e})", path) from None
    if not isinstance(msgs, list) or not all(isinstance(m, dict) for m in msgs):
        raise BadInput("CAN bus file is not a JSON list of message objects", path)
    if not msgs:
        return None, f"no CAN {message} messages in {path}"
    return msgs, None
