"""The allow-list unpickler: data pickles load; code execution and numpy-internals abuse are refused."""

import pickle
import struct

import numpy as np
import pytest

from gwdata.errors import BadInput
from gwdata.sources.safe_pickle import loads


def _frames():
    return [{"token": "a1b2c3d4e5f60718", "timestamp": 1620857889000000, "ego2global_rotation": np.array([1.0, 0, 0, 0]),
             "cams": {"CAM_F0": {"cam_intrinsic": np.eye(3), "distortion": np.zeros(5, np.float32)}},
             "anns": {"gt_boxes": np.zeros((2, 7)), "gt_names": np.array(["vehicle", "pedestrian"]),
                      "track_tokens": ["t1", "t2"], "obj": np.array(["x", None], dtype=object)},
             "driving_command": np.array([0, 1, 0, 0], np.int64), "scalar": np.float64(3.5), "set": {1, 2},
             "traffic_lights": [(12, True)], "sample_prev": None}]


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_data_pickles_round_trip(protocol):
    data = _frames()
    out = loads(pickle.dumps(data, protocol=protocol), "log.pkl")
    assert out[0]["token"] == data[0]["token"] and out[0]["set"] == {1, 2}
    np.testing.assert_array_equal(out[0]["anns"]["gt_boxes"], data[0]["anns"]["gt_boxes"])
    assert list(out[0]["anns"]["gt_names"]) == ["vehicle", "pedestrian"]
    assert list(out[0]["anns"]["obj"]) == ["x", None]
    assert out[0]["scalar"] == 3.5 and out[0]["cams"]["CAM_F0"]["distortion"].dtype == np.float32


class _Evil:
    def __reduce__(self):
        import os
        return (os.system, ("echo pwned",))


def test_code_execution_is_refused():
    with pytest.raises(BadInput, match=r"evil\.pkl: pickle references (posix|os)\.system"):
        loads(pickle.dumps([_Evil()]), "evil.pkl")


def _global(module, name):
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def _str(s):
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _bytes(b):
    return b"C" + bytes([len(b)]) + b


def _crafted_object_array(flags: int) -> bytes:
    """An array whose dtype state declares an object field with the list-pickle flag cleared.

    Unchecked, numpy rebuilds it from the raw bytes b'AAAAAAAA' as an object pointer: reading it segfaults.
    """
    d_obj = _global("numpy", "dtype") + b"(" + _str("O8") + b"\x89\x88tR" + \
        b"(K\x03" + _str("|") + b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK?tb"
    d_void = _global("numpy", "dtype") + b"(" + _str("V8") + b"\x89\x88tR"
    state = b"(K\x03" + _str("|") + b"N(" + _str("a") + b"t}" + _str("a") + b"(" + d_obj + b"K\x00ts" + \
        b"K\x08K\x01K" + bytes([flags]) + b"tb"
    arr = _global("numpy.core.multiarray", "_reconstruct") + b"(" + _global("numpy", "ndarray") + b"(K\x00t" + \
        _bytes(b"b") + b"tR(K\x01(K\x01t" + d_void + state + b"\x89" + _bytes(b"A" * 8) + b"tb."
    return b"\x80\x02" + arr


@pytest.mark.parametrize("flags", [0, 63])
def test_crafted_dtype_state_is_refused(flags):
    with pytest.raises(BadInput, match="crafted.pkl: pickle restores a numpy dtype with fields"):
        loads(_crafted_object_array(flags), "crafted.pkl")


def test_build_on_other_objects_is_refused():
    # BUILD on a plain dict would call its update with file data; no data pickle needs it
    payload = b"\x80\x02}(" + _str("a") + b"K\x01u}(" + _str("b") + b"K\x02ub."
    with pytest.raises(BadInput, match="sets the state of a dict"):
        loads(payload, "x.pkl")
