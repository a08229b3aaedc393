"""The unpickler's bound on hashing (a set or OrderedDict of many keys is charged to the pickle
opcode limit as it is built) and the static listing of a damaged stream's globals
(docs/mutation.md, group modelfile-pickle)."""

from __future__ import annotations

import io
import pickle

import pytest

from graspaudit.limits import LimitExceeded, limits_overridden
from graspaudit.modelfile.safepickle import RestrictedUnpickler, pickle_globals


class _Reduced:
    def __init__(self, factory, arg):
        self.factory, self.arg = factory, arg

    def __reduce__(self):
        return self.factory, (self.arg,)


def _load(obj):
    data = pickle.dumps(obj, protocol=3)  # protocol 2 names builtins as __builtin__
    return RestrictedUnpickler(io.BytesIO(data), module_classes=frozenset()).load()


@pytest.mark.parametrize("factory", [set, frozenset])
def test_the_keys_a_set_hashes_are_charged_to_the_opcode_limit(factory):
    keys = [(i, (i, i)) for i in range(10)]  # 10 tuples holding 40 more elements: 50 to hash
    with limits_overridden(pickle_opcodes=60):
        assert _load(_Reduced(factory, keys)) == factory(keys)
    with limits_overridden(pickle_opcodes=49):
        with pytest.raises(LimitExceeded) as info:
            _load(_Reduced(factory, keys))
    assert "hashing the keys of the model file's pickle" in str(info.value)
    assert info.value.limit == "pickle_opcodes"


def test_the_keys_of_an_ordered_dict_from_pairs_are_charged_too():
    from collections import OrderedDict

    pairs = [(f"k{i}", i) for i in range(30)]  # 30 pairs of 2: 90 to hash
    with limits_overridden(pickle_opcodes=100):
        assert _load(_Reduced(OrderedDict, pairs)) == OrderedDict(pairs)
    with limits_overridden(pickle_opcodes=80):
        with pytest.raises(LimitExceeded):
            _load(_Reduced(OrderedDict, pairs))


def test_a_damaged_stream_lists_the_globals_seen_before_the_damage():
    stream = b"\x80\x02cposix\nsystem\nq\x00X\x02\x00\x00\x00idq\x01\x85q\x02Rq\x03\xff\xfe"
    assert pickle_globals(stream) == ["<unreadable pickle stream>", "posix.system"]
    assert pickle_globals(b"\x80\x02cposix\nsystem\n.") == ["posix.system"]
