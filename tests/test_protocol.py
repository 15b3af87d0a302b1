"""The wire codec: round trips, bounded and typed decoding, the error-code mapping."""

from __future__ import annotations

import errno
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adapters_store.names import digest_of
from policylib.serve import protocol as P

REPO = Path(__file__).resolve().parents[1]
DIGEST = "sha256:" + "ab" * 32
FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
obs39 = st.lists(f32, min_size=39, max_size=39).map(lambda v: np.array(v, dtype=np.float32))
seqs = st.none() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
tasks = st.none() | st.text(min_size=1, max_size=128)
msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats()
    | st.text(max_size=50)
    | st.binary(max_size=200),
    lambda children: st.lists(children, max_size=8) | st.dictionaries(st.text(max_size=10), children, max_size=8),
    max_leaves=30,
)
maps = st.dictionaries(
    st.sampled_from(["obs", "seq", "task", "bundle", "digest", "x"]) | st.text(max_size=5),
    msgpack_values | obs39.map(lambda a: a.tobytes()),
    max_size=5,
)


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# --------------------------------------------------------------------------- round trips


@FAST
@given(obs=obs39, seq=seqs, task=tasks)
def test_act_request_round_trip(obs, seq, task):
    data = P.encode_act(obs, seq, task)
    got, gseq, gtask = P.decode_act(data)
    assert same_bits(got, obs) and gseq == seq and gtask == task
    model = P.decode_request(P.ACT, data)
    assert same_bits(model.obs, obs) and model.seq == seq and model.task == task
    assert P.encode(model) == data  # one encoder: the model and the hot path write the same bytes
    assert data == msgpack.packb(
        {
            "obs": obs.astype("<f4").tobytes(),
            **({} if seq is None else {"seq": seq}),
            **({} if task is None else {"task": task}),
        }
    )


@FAST
@given(obs=st.lists(st.floats(width=32) | st.integers(-(2**31), 2**31), min_size=39, max_size=39))
def test_act_obs_as_list_of_numbers(obs):
    data = msgpack.packb({"obs": obs})
    got = P.decode_act(data)[0]
    assert got.dtype == np.float32 and got.shape == (39,)
    assert np.array_equal(got, np.array(obs, dtype=np.float32), equal_nan=True)


@FAST
@given(
    action=st.lists(f32, min_size=4, max_size=4).map(lambda v: np.array(v, np.float32)),
    seq=seqs,
    task=st.text(min_size=1, max_size=128),
)
def test_act_reply_round_trip(action, seq, task):
    r = P.decode_act_reply(P.ActReplyEncoder(task, DIGEST)(action, seq))
    assert same_bits(r.action, action) and r.task == task and r.adapter == DIGEST and r.seq == seq


digests = st.binary(min_size=32, max_size=32).map(lambda b: "sha256:" + b.hex())
action4 = st.lists(f32, min_size=4, max_size=4).map(lambda v: np.array(v, np.float32))


def _canonical_reply(action, task, adapter, seq=None) -> bytes:
    m = {"action": np.asarray(action).astype("<f4").tobytes(), "task": task, "adapter": adapter}
    if seq is not None:
        m["seq"] = seq
    return msgpack.packb(m, use_bin_type=True)


@FAST
@given(action=action4, seq=seqs, task=st.text(min_size=1, max_size=128), adapter=digests)
def test_act_reply_encoder_writes_canonical_msgpack(action, seq, task, adapter):
    data = P.ActReplyEncoder(task, adapter)(action, seq)
    assert data == _canonical_reply(action, task, adapter, seq)
    assert P.encode(P.ActReply(action=action, task=task, adapter=adapter, seq=seq)) == data  # one encoder
    r = P.decode_act_reply(data)
    assert same_bits(r.action, action) and (r.task, r.adapter, r.seq) == (task, adapter, seq)
    model = P.decode_reply(P.ACT, data)
    assert same_bits(model.action, action) and (model.task, model.adapter, model.seq) == (task, adapter, seq)


def test_act_reply_encoder_packs_other_shapes_and_dtypes_canonically():
    enc = P.ActReplyEncoder("reach-v3", DIGEST)
    for a in (np.zeros(5, np.float32), np.zeros(4, np.float64), np.zeros(4, ">f4"), np.zeros(100, np.float32)):
        assert enc(a) == _canonical_reply(a, "reach-v3", DIGEST)
        assert enc(a, 7) == _canonical_reply(a, "reach-v3", DIGEST, 7)


def test_act_reply_decoder_validates_every_reply():
    good = P.ActReplyEncoder("reach-v3", DIGEST)(np.ones(4, np.float32))
    P.decode_act_reply(good)
    bad_digest = P.ActReplyEncoder("reach-v3", "sha256:" + "zz" * 32)(np.ones(4, np.float32))
    with pytest.raises(P.BadReply, match="adapter must match"):
        P.decode_act_reply(bad_digest)
    with pytest.raises(P.BadReply, match="malformed act reply"):
        P.decode_act_reply(good + b"\x00")  # trailing bytes
    with pytest.raises(P.BadReply, match="malformed act reply"):
        P.decode_act_reply(good[:-1])


@FAST
@given(obs=obs39)
def test_canonical_act_request_fast_path_agrees_with_msgpack(obs):
    data = P.encode_act(obs)
    assert data[:7] == b"\x81\xa3obs\xc4\x9c" and len(data) == 163  # the fast layout
    fast = P.decode_act(data)
    model = P.decode_request(P.ACT, data)
    assert same_bits(fast[0], model.obs) and same_bits(fast[0], obs) and fast[1:] == (None, None)
    # the same obs in a non-canonical encoding (bin16 header) takes msgpack and agrees
    bin16 = b"\x81\xa3obs\xc5\x00\x9c" + obs.astype("<f4").tobytes()
    assert same_bits(P.decode_act(bin16)[0], obs)
    with pytest.raises(P.BadRequest, match="malformed msgpack"):
        P.decode_act(data + b"\x00")  # one byte more: not the fast layout, and msgpack refuses it


@FAST
@given(
    task=st.text(min_size=1, max_size=128),
    select_ms=st.floats(allow_nan=False),
    cached=st.booleans(),
    bundle=st.binary(min_size=1, max_size=2000),
)
def test_control_messages_round_trip(task, select_ms, cached, bundle):
    sel = P.SelectRequest(task=task)
    assert P.decode_request(P.SELECT, P.encode(sel)) == sel
    rep = P.SelectReply(task=task, adapter=DIGEST, select_ms=select_ms, cached=cached)
    assert P.decode_reply(P.SELECT, P.encode(rep)) == rep and rep.swap_ms == select_ms  # the older name, beside it
    add = P.AddRequest(task=task, adapter=bundle, digest=digest_of(bundle))
    assert P.decode_request(P.ADD, P.encode(add)) == add and P.unpack(P.encode(add), P.ADD).keys() == {
        "task",
        "adapter",
        "digest",
    }
    assert P.decode_request(P.ADD, P.encode(P.AddRequest(task=task, adapter=bundle))).digest is None
    older = P.pack({"task": task, "bundle": bundle})  # the older name of the field, read for one release
    assert P.decode_request(P.ADD, older).adapter == bundle
    added = P.AddReply(task=task, adapter=DIGEST, existed=cached)
    assert P.decode_reply(P.ADD, P.encode(added)) == added
    st_ = P.StatusReply(
        robot="r",
        active_task=task,
        adapter=DIGEST,
        base=DIGEST,
        cached_tasks=[task],
        tasks=[task],
        served=3,
        errors=1,
        uptime_s=1.5,
    )
    assert P.decode_reply(P.STATUS, P.encode(st_)) == st_
    ev = P.decode_event(P.encode_event("episode", task=task, success=cached, steps=7))
    assert ev.event == "episode" and ev.task == task and ev.model_extra == {"success": cached, "steps": 7}
    assert P.decode_event(P.encode(ev)) == ev
    assert P.decode_request(P.STATUS, P.encode(P.StatusRequest())) == P.StatusRequest()


@FAST
@given(code=st.sampled_from(P.ERROR_CODES) | st.text(max_size=40), message=st.text(max_size=P.MAX_STR))
def test_error_replies_round_trip(code, message):
    err = P.decode_error(P.encode_error(code, message))
    assert (err.code, err.message) == (code, message)
    assert type(err) is P.REMOTE_ERRORS.get(code, P.ServiceError)
    assert P.decode_error(P.encode(P.ErrorReply(error=code, message=message))).message == message


def test_status_request_may_be_empty():
    assert isinstance(P.decode_request(P.STATUS, None), P.StatusRequest)
    assert isinstance(P.decode_request(P.STATUS, b""), P.StatusRequest)
    assert isinstance(P.decode_request(P.STATUS, P.pack({})), P.StatusRequest)


# --------------------------------------------------------------------------- hostile input


@FAST
@given(data=st.binary(max_size=600))
def test_random_bytes_only_raise_protocol_errors(data):
    for endpoint in P.QUERYABLES:
        try:
            P.decode_request(endpoint, data)
        except P.ProtocolError:
            pass
        try:
            P.decode_reply(endpoint, data)
        except P.BadReply:
            pass
    _only_protocol_errors(data)


def _only_protocol_errors(data: bytes) -> None:
    """Every decoder given ``data`` returns or raises a ProtocolError subclass (the reply decoders: BadReply)."""
    for decode in (P.decode_act, P.decode_event):
        try:
            decode(data)
        except P.ProtocolError:
            pass
    try:
        P.decode_act_reply(data)
    except P.BadReply:
        pass
    assert isinstance(P.decode_error(data), P.ServiceError)  # never raises


@FAST
@given(
    m=maps
    | st.dictionaries(
        st.sampled_from(["action", "task", "adapter", "seq", "error", "message", "event"]), msgpack_values, max_size=5
    )
)
def test_random_maps_to_every_decoder_only_raise_protocol_errors(m):
    data = msgpack.packb(m, use_bin_type=True)
    _only_protocol_errors(data)
    for endpoint in P.QUERYABLES:
        try:
            P.decode_reply(endpoint, data)
        except P.BadReply:
            pass


@FAST
@given(m=maps)
def test_random_maps_only_raise_protocol_errors_and_fast_path_agrees(m):
    data = msgpack.packb(m, use_bin_type=True)
    for endpoint in P.QUERYABLES:
        try:
            P.decode_request(endpoint, data)
        except P.ProtocolError:
            pass
    try:
        fast = P.decode_act(data)
    except P.ProtocolError as e:
        fast = type(e)
    try:
        model = P.decode_request(P.ACT, data)
        slow = (model.obs, model.seq, model.task)
    except P.ProtocolError as e:
        slow = type(e)
    if isinstance(fast, tuple) and isinstance(slow, tuple):
        assert same_bits(fast[0], slow[0]) and fast[1:] == slow[1:]
    else:
        assert fast == slow  # the same error class from both decoders


@FAST
@given(data=st.binary(min_size=1, max_size=64))
def test_truncated_valid_messages_are_bad_requests(data):
    full = P.encode_act(np.zeros(39, np.float32), 1, "reach-v3")
    cut = full[: len(data) % len(full)]
    with pytest.raises(P.BadRequest, match="malformed msgpack|must be a msgpack map"):
        P.decode_act(cut)


@pytest.mark.parametrize("endpoint", P.QUERYABLES)
def test_oversize_is_rejected_before_unpacking(endpoint):
    data = b"\x00" * (P.MAX_PAYLOAD[endpoint] + 1)  # not even msgpack: the size check comes first
    with pytest.raises(P.TooLarge, match=r"exceeds the \d+ byte limit"):
        P.decode_request(endpoint, data)


@pytest.mark.parametrize(
    ("payload", "error", "match"),
    [
        (b"\xc1", P.BadRequest, r"malformed msgpack.*FormatError"),
        (msgpack.packb({"obs": b""}) + b"\x00", P.BadRequest, "malformed msgpack.*ExtraData"),
        (msgpack.packb([1, 2, 3]), P.BadRequest, "must be a msgpack map, got list"),
        (msgpack.packb({1: 2}), P.BadRequest, "malformed msgpack"),  # strict_map_key
        (msgpack.packb({"obs": msgpack.ExtType(3, b"x")}), P.BadRequest, "ext types are not allowed"),
        (msgpack.packb({"obs": msgpack.Timestamp(1, 0)}, datetime=False), P.BadRequest, "ext types are not allowed"),
        (msgpack.packb({"obs": "x" * 2000}), P.BadRequest, "max_str_len"),
        (msgpack.packb({"obs": [0.0] * 2000}), P.BadRequest, "max_array_len"),
        (msgpack.packb({str(i): i for i in range(20)}), P.BadRequest, "max_map_len"),
        (msgpack.packb({"seq": 1}), P.BadRequest, "obs: Field required"),
        (msgpack.packb({"obs": b"\x00" * 155}), P.BadObservation, "not a multiple of 4"),
        (msgpack.packb({"obs": "abc"}), P.BadObservation, "obs must be float32 bin"),
        (msgpack.packb({"obs": [True] * 39}), P.BadObservation, "values must be numbers, got bool"),
        (msgpack.packb({"obs": ["a"] * 39}), P.BadObservation, "values must be numbers, got str"),
        (msgpack.packb({"obs": [0.0] * 39, "seq": "1"}), P.BadRequest, "seq must be an integer"),
        (msgpack.packb({"obs": [0.0] * 39, "seq": 1.5}), P.BadRequest, "seq must be an integer"),
        (msgpack.packb({"obs": [0.0] * 39, "task": 3}), P.BadRequest, "task must be a non-empty string"),
        (msgpack.packb({"obs": [0.0] * 39, "task": "t" * 129}), P.BadRequest, "task must be a non-empty string"),
    ],
)
def test_act_decode_errors(payload, error, match):
    with pytest.raises(error, match=match):
        P.decode_act(payload)
    with pytest.raises(error):
        P.decode_request(P.ACT, payload)


def test_obs_of_other_length_or_dtype_decodes_for_the_runtime_to_reject():
    # length and finiteness are the runtime's check (against its base): the codec keeps the values
    assert P.decode_act(msgpack.packb({"obs": np.zeros(39, np.float64).tobytes()}))[0].shape == (78,)
    assert P.decode_act(msgpack.packb({"obs": [1e300] * 39}))[0][0] == np.inf
    assert P.decode_act(msgpack.packb({"obs": [2**64 - 1] * 39}))[0].dtype == np.float32


def test_publish_request_names_the_adapter_and_reads_the_older_name():
    from policylib.serve.protocol import registry as rp

    data = b"adapter bytes"
    req = rp.PublishRequest(task="t", adapter=data, digest=digest_of(data))
    assert P.unpack(rp.encode_message(req), P.ADD).keys() == {"task", "adapter", "digest"}
    older = P.pack({"task": "t", "bundle": data, "digest": digest_of(data)})
    assert rp.decode_registry_request(rp.PUBLISH, older) == req
    with pytest.raises(P.BadRequest, match="registry publish request: adapter: Field required"):
        rp.decode_registry_request(rp.PUBLISH, P.pack({"task": "t", "digest": digest_of(data)}))


@pytest.mark.parametrize(
    ("endpoint", "obj", "match"),
    [
        (P.SELECT, {}, "task: Field required"),
        (P.SELECT, {"task": ""}, "task: String should have at least 1 character"),
        (P.SELECT, {"task": 5}, "task: Input should be a valid string"),
        (P.ADD, {"task": "t"}, "adapter: Field required"),
        (P.ADD, {"task": "t", "adapter": "not-bytes"}, "adapter: Input should be a valid bytes"),
        (P.ADD, {"task": "t", "bundle": "not-bytes"}, "bundle: Input should be a valid bytes"),
        (P.ADD, {"task": "t", "adapter": b"x", "digest": "md5:00"}, "digest: String should match pattern"),
    ],
)
def test_control_decode_errors(endpoint, obj, match):
    with pytest.raises(P.BadRequest, match=match):
        P.decode_request(endpoint, msgpack.packb(obj))


def test_a_select_reply_of_an_older_server_is_read():
    """A reply naming the select time only ``swap_ms`` (the older name) reads as ``select_ms``; a new one sends both."""
    old = P.decode_reply(P.SELECT, msgpack.packb({"task": "t", "adapter": DIGEST, "swap_ms": 1.5, "cached": True}))
    assert (old.select_ms, old.swap_ms, old.cached) == (1.5, 1.5, True)
    sent = msgpack.unpackb(P.encode(P.SelectReply(task="t", adapter=DIGEST, select_ms=0.25)))
    assert (sent["select_ms"], sent["swap_ms"]) == (0.25, 0.25)
    with pytest.raises(P.BadReply, match="select_ms"):
        P.decode_reply(P.SELECT, msgpack.packb({"task": "t", "adapter": DIGEST}))


def test_bad_replies_are_bad_reply():
    with pytest.raises(P.BadReply, match="malformed act reply"):
        P.decode_act_reply(msgpack.packb({"action": b"\x00" * 12, "task": "t", "adapter": DIGEST}))
    with pytest.raises(P.BadReply, match="adapter: String should match pattern"):
        P.decode_reply(P.SELECT, msgpack.packb({"task": "t", "adapter": "x", "swap_ms": 1.0}))


# --------------------------------------------------------------------------- keys and errors


def test_keys():
    k = P.Keys("robot0")
    assert (k.act, k.select, k.status, k.add, k.events, k.alive) == (
        "policylib/robot0/act",
        "policylib/robot0/select",
        "policylib/robot0/status",
        "policylib/robot0/adapters/add",
        "policylib/robot0/events",
        "policylib/robot0/alive",
    )
    assert P.key("arm-2", P.ADD) == "policylib/arm-2/adapters/add"
    assert P.liveliness_key("arm-2") == "policylib/arm-2/alive"
    with pytest.raises(P.BadRequest, match="invalid robot id"):
        P.liveliness_key("*")


@pytest.mark.parametrize("robot", ["", "a/b", "*", "**", "r$x", "r?", "r#", "x" * 65, 3])
def test_invalid_robot_ids(robot):
    with pytest.raises(P.BadRequest, match="invalid robot id"):
        P.Keys(robot)


def test_unknown_endpoint():
    with pytest.raises(ValueError, match="unknown endpoint 'nope'"):
        P.key("robot0", "nope")


def test_error_code_mapping():
    from adapters_store import errors as se
    from policylib import errors as pe

    cases = {
        pe.BadObservation("x"): "bad_obs",
        pe.NoActiveTask("x"): "no_active_task",
        pe.TaskMismatch("x"): "task_mismatch",
        pe.BadPolicyError("x"): "bad_policy",
        pe.UntrustedAdapterError("x"): "untrusted_adapter",
        pe.ConfigError("x"): "bad_request",
        pe.CheckpointError("x"): "internal",
        pe.PolicylibError("x"): "internal",
        pe.RemoteUnknownTask("x"): "internal",  # a client-side error inside the server is the server's failure
        se.UnknownTask("x"): "unknown_task",
        se.ObjectNotFound("x"): "unknown_task",
        pe.UnknownTaskError("x"): "bad_request",  # not a task at all; a task without an adapter is unknown_task
        se.InvalidName("x"): "bad_request",
        se.IncompatibleAdapter("x"): "incompatible_adapter",
        pe.IncompatibleAdapterError("x"): "incompatible_adapter",
        se.CorruptObject("x"): "corrupt_adapter",
        se.NotSafetensors("x"): "corrupt_adapter",
        se.NonFiniteValues("x"): "corrupt_adapter",
        pe.AdapterError("x"): "corrupt_adapter",
        P.BadRequest("x"): "bad_request",
        P.BadObservation("x"): "bad_obs",
        P.TooLarge("x"): "too_large",
        P.DigestMismatch("x"): "corrupt_adapter",
        se.LockTimeout("x"): "storage_error",
        se.BadRef("x"): "storage_error",  # a FIFO, link or malformed ref: the store is damaged there
        se.StoreError("x"): "storage_error",
        OSError(errno.ENOSPC, "No space left on device"): "storage_error",
        OSError(errno.EROFS, "Read-only file system"): "storage_error",
        OSError(errno.EDQUOT, "Disk quota exceeded"): "storage_error",
        KeyError("x"): "internal",
        ZeroDivisionError(): "internal",
    }
    for exc, code in cases.items():
        assert P.code_of(exc) == code, exc
        assert code in P.ERROR_CODES


def test_every_error_code_has_a_class_and_a_remote_class():
    import inspect

    from adapters_store.errors import UnknownTask
    from policylib import errors as pe
    from policylib.serve.protocol.errors import foreign_codes

    classes = [c for _, c in inspect.getmembers(pe, inspect.isclass) if issubclass(c, pe.PolicylibError)]
    server_side = {c.__dict__["code"] for c in classes if "code" in c.__dict__ and not issubclass(c, pe.ServiceError)}
    # unknown_task (a task without an adapter) is the store's UnknownTask alone: no policylib class has it
    assert server_side == set(P.ERROR_CODES) - {"internal", "unknown_task"}
    assert foreign_codes()[UnknownTask] == "unknown_task"
    assert set(P.REMOTE_ERRORS) == set(P.ERROR_CODES)
    for code, cls in P.REMOTE_ERRORS.items():
        assert cls.__module__ == "policylib.errors" and cls.code == code
        assert isinstance(P.service_error(code, "m"), cls)


def test_error_payload_and_client_side_errors():
    code, payload = P.error_payload(P.TooLarge("act payload of 9 bytes exceeds the 8 byte limit"))
    assert code == "too_large"
    err = P.decode_error(payload)
    assert isinstance(err, P.RemoteTooLarge) and err.code == "too_large"
    with pytest.raises(P.ServiceError, match="too_large: act payload of 9 bytes"):
        raise err
    with pytest.raises(P.RemoteInternal, match="internal: unreadable error reply"):
        raise P.decode_error(b"\xc1")
    odd = P.service_error("future_code", "something new")
    assert type(odd) is P.ServiceError and odd.code == "future_code"
    long = P.error_message(ValueError("x" * 5000))
    assert len(long) <= P.MAX_STR and long.endswith("...")


def test_protocol_and_supervisor_stay_light():
    """The protocol imports neither zenoh nor the runtime; the supervisor never imports the runtime or torch."""
    code = (
        "import sys; import policylib.serve.protocol; assert 'zenoh' not in sys.modules; "
        "assert 'policylib.serve.runtime' not in sys.modules; import supervisor.api; "
        "assert 'policylib.serve.runtime' not in sys.modules and 'torch' not in sys.modules, sorted(sys.modules)"
    )
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_status_reply_of_a_large_library_decodes():
    """A robot with a thousand tasks: the reply's task list and task -> adapter map both decode."""
    tasks = [f"task-{i:04d}" for i in range(1002)]
    st_ = P.StatusReply(
        robot="r",
        active_task=tasks[0],
        adapter=DIGEST,
        base=DIGEST,
        cached_tasks=tasks[:3],
        tasks=tasks,
        adapters=dict.fromkeys(tasks, DIGEST),
        served=0,
        errors=0,
        uptime_s=1.0,
    )
    got = P.decode_reply(P.STATUS, P.encode(st_))
    assert got.adapters == dict.fromkeys(tasks, DIGEST) and got.tasks == tasks
