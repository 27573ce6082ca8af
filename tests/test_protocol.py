"""Wire protocol: keys round-trip, payloads validate, and every malformed message is refused."""

import math

import msgpack
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cbfmix.protocol import DropCounter, Keys, ProtocolError, decode, encode

K = Keys("cbfmix")
IDS = range(1, 6)


def pose(**over):
    base = {"id": 2, "seq": 7, "stamp": 1.5, "x": 0.1, "y": -0.2, "yaw": 0.0}
    base.update(over)
    return base


def test_keys_round_trip():
    assert K.parse(K.pose(3)) == ("pose", (3,))
    assert K.parse(K.cmd(3)) == ("cmd", (3,))
    assert K.parse(K.human(5)) == ("human", (5,))
    assert K.parse(K.extra(1)) == ("extra", (1,))
    assert K.parse(K.state(2)) == ("state", (2,))
    assert K.parse(K.solver(1, 2)) == ("solver", (1, 2))
    assert K.parse(K.telemetry(4)) == ("telemetry", (4,))
    assert K.parse(K.truth()) == ("truth", ())
    for bad in ("other/robot/1/pose", "cbfmix/robot/x/pose", "cbfmix/robot/1/speed", "cbfmix"):
        with pytest.raises(ProtocolError):
            K.parse(bad)


def test_valid_pose_decodes():
    msg = decode("pose", encode("pose", **pose()), key_ids=(2,), valid_ids=IDS)
    assert msg["x"] == 0.1 and msg["v"] == 1


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\xc1garbage", "undecodable"),
        (msgpack.packb([1, 2, 3]), "not a map"),
        (msgpack.packb({**pose(), "v": 2}), "wrong version"),
        (msgpack.packb({k: v for k, v in {**pose(), "v": 1}.items() if k != "x"}), "missing field"),
        (msgpack.packb({**pose(x="zero"), "v": 1}), "bad field"),
        (msgpack.packb({**pose(x=math.nan), "v": 1}), "bad field"),
        (msgpack.packb({**pose(x=math.inf), "v": 1}), "bad field"),
        (msgpack.packb({**pose(seq=True), "v": 1}), "bad field"),
        (msgpack.packb({**pose(id=3), "v": 1}), "sender mismatch"),
    ],
    ids=["garbage", "list", "version", "missing", "string", "nan", "inf", "bool-int", "spoofed-id"],
)
def test_malformed_payloads_are_refused(payload, reason):
    with pytest.raises(ProtocolError) as exc:
        decode("pose", payload, key_ids=(2,), valid_ids=IDS)
    assert exc.value.reason == reason


def test_unknown_robot_is_refused():
    with pytest.raises(ProtocolError) as exc:
        decode("pose", encode("pose", **pose(id=9)), key_ids=(9,), valid_ids=IDS)
    assert exc.value.reason == "unknown robot"


def test_solver_message_checks_both_ends_and_plain_data():
    ok = {
        "src": 1,
        "dst": 2,
        "seq": 0,
        "stamp": 0.0,
        "tick": 3,
        "round": 1,
        "kind": "admm_up",
        "data": {"v": [0.1, 0.2]},
    }
    assert decode("solver", encode("solver", **ok), key_ids=(1, 2), valid_ids=IDS)["data"]["v"] == [
        0.1,
        0.2,
    ]
    with pytest.raises(ProtocolError):
        decode("solver", encode("solver", **ok), key_ids=(1, 3), valid_ids=IDS)
    with pytest.raises(ProtocolError):
        decode(
            "solver",
            encode("solver", **{**ok, "data": {"v": [math.nan]}}),
            key_ids=(1, 2),
            valid_ids=IDS,
        )


@given(st.binary(max_size=200))
def test_random_bytes_never_crash_the_decoder(data):
    try:
        decode("pose", data, key_ids=(2,), valid_ids=IDS)
    except ProtocolError:
        pass


def test_drop_counter():
    c = DropCounter()
    c.drop("bad field")
    c.drop("bad field")
    c.drop("undecodable")
    assert c.total == 3 and c.as_dict() == {"bad field": 2, "undecodable": 1}


def test_a_solvers_bundle_names_its_destinations_in_its_key_and_its_parts():
    from cbfmix.protocol import MAX_PARTS, Keys, ProtocolError, decode, encode

    k = Keys()
    key = k.solvers(2, [1, 3, 4])
    assert k.parse(key) == ("solvers", (2, 1, 3, 4))
    for bad in (k.solvers(2, [3, 1]), k.solvers(2, [1, 1]), k.solvers(2, range(MAX_PARTS + 1))):
        with pytest.raises(ProtocolError, match="bad key"):
            k.parse(bad)

    def part(d, **kw):
        return {"dst": d, "tick": 3, "round": 0, "kind": "pl", "data": {"x": 1.0}, **kw}

    def payload(parts, src=2):
        return encode("solvers", src=src, seq=1, stamp=0.1, parts=parts)

    ok = decode("solvers", payload([part(1), part(3), part(4)]), key_ids=(2, 1, 3, 4),
                valid_ids=range(1, 6))  # fmt: skip
    assert [p["dst"] for p in ok["parts"]] == [1, 3, 4]
    cases = [
        (payload([part(1), part(3)]), "sender mismatch"),  # a destination the key names is absent
        (payload([part(1), part(4), part(3)]), "sender mismatch"),  # not the key's order
        (payload([part(1), part(3), part(4)], src=5), "sender mismatch"),
        (payload([part(1), part(3), part(4, data={"x": float("nan")})]), "bad field"),
        (payload([part(1), part(3), {"dst": 4}]), "bad field"),
        (payload([]), "bad field"),
    ]
    for pl, reason in cases:
        with pytest.raises(ProtocolError, match=reason):
            decode("solvers", pl, key_ids=(2, 1, 3, 4), valid_ids=range(1, 6))
    with pytest.raises(ProtocolError, match="unknown robot"):
        decode("solvers", payload([part(1), part(9)]), key_ids=(2, 1, 9), valid_ids=range(1, 6))


# ---- the validators' fast paths against the plain recursive definition (the oracle)


def _plain_finite_tree(v, depth=0):
    if depth > 4:
        return False
    if isinstance(v, bool) or v is None or isinstance(v, str) or isinstance(v, int):
        return True
    if isinstance(v, float):
        return math.isfinite(v)
    if isinstance(v, list):
        return all(_plain_finite_tree(x, depth + 1) for x in v)
    if isinstance(v, dict):
        return all(isinstance(k, str) and _plain_finite_tree(x, depth + 1) for k, x in v.items())
    return False


_scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**63), 2**63 - 1),
    st.booleans(),
    st.none(),
    st.text(max_size=3),
    st.binary(max_size=3),
)
_trees = st.recursive(
    _scalars,
    lambda kids: st.one_of(
        st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=2), kids, max_size=3)
    ),
    max_leaves=25,
)


@given(_trees)
def test_the_tree_check_agrees_with_the_plain_recursive_one(tree):
    from cbfmix.protocol import _finite_tree

    # through msgpack, as on the wire (tuples become lists, keys stay strings)
    wire = msgpack.unpackb(msgpack.packb(tree), raw=False, strict_map_key=False)
    assert _finite_tree(wire) == _plain_finite_tree(wire)


@given(st.lists(_scalars, max_size=8))
def test_the_number_list_check_refuses_bools_and_non_finite(values):
    from cbfmix.protocol import _check

    plain = all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in values
    )
    assert _check("F", values) == plain
    assert _check("f", values[0] if values else 0.0) == (
        not values
        or (
            isinstance(values[0], (int, float))
            and not isinstance(values[0], bool)
            and math.isfinite(values[0])
        )
    )


_leaf = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 5), st.booleans(),
    st.none(), st.text(max_size=2), st.binary(max_size=2),
)  # fmt: skip
_tree = st.recursive(
    _leaf,
    lambda kids: st.one_of(
        st.lists(kids, max_size=3),
        st.dictionaries(st.one_of(st.text(max_size=2), st.integers(0, 3)), kids, max_size=3),
    ),
    max_leaves=12,
)


@settings(max_examples=600)
@given(_tree, st.integers(0, 5))
@example({"a": [1.0]}, 3)  # a vector one level too deep
@example({"a": []}, 3)
@example({"a": {}}, 4)
@example({"a": [[1.0, float("nan")]]}, 0)
def test_the_free_form_check_follows_the_plain_data_rule(value, depth):
    """protocol._finite_tree (inlined fast paths for a message's common fields) against the
    plain recursive rule at every starting depth, maps with non-string keys included."""
    from cbfmix.protocol import _finite_tree

    assert _finite_tree(value, depth) == _plain_finite_tree(value, depth)


_part_field = st.one_of(_leaf, st.dictionaries(st.text(max_size=2), _leaf, max_size=2))


@given(
    st.one_of(
        st.dictionaries(
            st.sampled_from(["dst", "tick", "round", "kind", "data", "x"]), _part_field
        ),
        _leaf,
    )
)
@example({"dst": 2, "tick": 3, "round": 0, "kind": "pl", "data": {"x": [0.1, 0.2]}})
@example({"dst": 2, "tick": 3, "round": True, "kind": "pl", "data": {}})
@example({"dst": 2, "tick": 3, "kind": "pl", "data": {}})
@example({"dst": 2, "tick": 3, "round": 0, "kind": "pl", "data": {"x": float("inf")}})
def test_the_part_check_is_the_part_schema(part):
    """protocol._part (the inlined check of a solvers part) accepts exactly what checking
    protocol.PART field by field accepts, so the two cannot drift apart."""
    from cbfmix.protocol import PART, _check, _part

    by_schema = isinstance(part, dict) and all(
        k in part and _check(t, part[k]) for k, t in PART.items()
    )
    assert _part(part) == by_schema
