"""The peers of the act path: the usual ways to serve a policy to a controller, each with the project's ``Runtime``.

- **websocket + msgpack**, as openpi serves a policy: a ``websockets`` asyncio server, one
  connection per controller, the server's metadata sent first; each request a msgpack map
  ``{"obs": <array>}``, each reply ``{"actions": <array>}``, arrays packed as openpi's
  ``msgpack_numpy`` packs them (:func:`packb`, :func:`unpackb`). The client is
  ``websockets.sync.client`` (:class:`WebsocketPeer`).
- **gRPC**, as LeRobot's asynchronous inference serves: ``grpcio`` with a thread pool of
  :data:`GRPC_WORKERS` workers; one generic unary method (:data:`GRPC_METHOD`), bytes in and
  bytes out (identity serializers, no generated stubs), carrying the same msgpack maps
  (:class:`GrpcPeer`).
- **the websocket floor** (``websocket --echo``): the same server answering every message
  with a ready-made reply of an act reply's size, no decode, act or encode, the websocket
  counterpart of the raw zenoh echo.
- **the same act inside a zenoh callback**: a queryable on ``policylib/<robot>/act`` whose
  callback decodes the request, computes :meth:`~policylib.serve.runtime.Runtime.act` and
  replies on Zenoh's own thread, with no hand-off to an act thread. It speaks the act
  contract of ``policylib serve`` (:class:`~policylib.serve.client.PolicyClient` talks to it).

Every server holds one :class:`~policylib.serve.runtime.Runtime` on the benchmark's store
(merged, as ``policylib serve`` by default), runs as
``python -m benchmarks.peers websocket|grpc|callback ...`` until SIGTERM, then prints
``{"served": n, "errors": e}`` as one JSON line on stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from policylib.errors import BadReply, ServiceError, ServiceTimeout
from policylib.spec import ACT_DIM

#: The gRPC service and its one method (a generic handler: no .proto, no generated code).
GRPC_SERVICE = "benchmarks.Policy"
GRPC_METHOD = f"/{GRPC_SERVICE}/Act"
#: Worker threads of the gRPC server (as LeRobot's policy server).
GRPC_WORKERS = 4
#: Seconds a client waits for its server to come up.
CONNECT_TIMEOUT_S = 60.0
#: Seconds a client waits for one reply.
REPLY_TIMEOUT_S = 5.0


# --------------------------------------------------------------------------- the msgpack layout of arrays


def _pack_array(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_array(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """msgpack with NumPy arrays as maps of data, dtype and shape (openpi's ``msgpack_numpy`` layout)."""
    return msgpack.packb(obj, default=_pack_array)


def unpackb(data: bytes) -> Any:
    """The inverse of :func:`packb` (arrays come back as read-only views of ``data``)."""
    return msgpack.unpackb(data, object_hook=_unpack_array)


#: The websocket echo's reply: an act reply's layout and size (float32 actions).
ECHO_REPLY = packb({"actions": np.zeros(ACT_DIM, np.float32)})


# --------------------------------------------------------------------------- servers


class _Counts:
    """Requests served and errors of one server, printed as JSON when it stops."""

    def __init__(self) -> None:
        self.served = 0
        self.errors = 0

    def report(self) -> None:
        print(json.dumps({"served": self.served, "errors": self.errors}), flush=True)


def _runtime(store_dir: Path, task: str) -> Any:
    """A runtime on the store's only base with ``task`` active and its merged policy in place."""
    from adapters_store import Store
    from policylib.serve.runtime import Runtime, find_base

    store = Store(store_dir)
    rt = Runtime(store, find_base(store), merge=True)
    rt.select(task, must_persist=False)
    rt.settle()
    return rt


def _act_reply(rt: Any, data: bytes, counts: _Counts) -> bytes:
    """The reply of the websocket and gRPC peers to one request: ``{"actions": ...}`` or ``{"error": ...}``."""
    try:
        reply = packb({"actions": rt.act(unpackb(data)["obs"]).action})
        counts.served += 1
        return reply
    except Exception as e:
        counts.errors += 1
        return packb({"error": f"{type(e).__name__}: {e}"})


def _wait_sigterm() -> None:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    while not stop.wait(0.25):
        pass


def websocket_server(store_dir: Path, task: str, port: int, host: str = "127.0.0.1", echo: bool = False) -> None:
    """Serve ``task``'s act over a websocket with msgpack until SIGTERM (openpi's server layout).

    :param store_dir: the store.
    :param task: the task to serve.
    :param port: the TCP port to listen on.
    :param host: the address to listen on.
    :param echo: the websocket floor instead: answer every message with a ready-made reply of
        an act reply's layout and size (:data:`ECHO_REPLY`), with no decode, act or encode.
    """
    import asyncio

    from websockets.asyncio.server import serve

    rt, counts = (None if echo else _runtime(store_dir, task)), _Counts()

    async def handler(ws: Any) -> None:
        await ws.send(packb({"task": task}))  # the server's metadata first, as openpi's server sends it
        async for message in ws:
            if rt is None:
                counts.served += 1
                await ws.send(ECHO_REPLY)
            else:
                await ws.send(_act_reply(rt, message, counts))

    async def run() -> None:
        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        loop.add_signal_handler(signal.SIGTERM, stop.set_result, None)
        async with serve(handler, host, port, compression=None, max_size=None):
            await stop

    asyncio.run(run())
    if rt is not None:
        rt.close()
    counts.report()


def grpc_server(store_dir: Path, task: str, port: int, host: str = "127.0.0.1") -> None:
    """Serve ``task``'s act over gRPC (one generic unary method, bytes in and out) until SIGTERM.

    :param store_dir: the store.
    :param task: the task to serve.
    :param port: the TCP port to listen on.
    :param host: the address to listen on.
    """
    from concurrent import futures

    import grpc

    rt, counts = _runtime(store_dir, task), _Counts()

    def act(request: bytes, context: Any) -> bytes:
        return _act_reply(rt, request, counts)

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=GRPC_WORKERS))
    handler = grpc.method_handlers_generic_handler(GRPC_SERVICE, {"Act": grpc.unary_unary_rpc_method_handler(act)})
    server.add_generic_rpc_handlers((handler,))
    server.add_insecure_port(f"{host}:{port}")
    server.start()
    _wait_sigterm()
    server.stop(grace=1.0).wait()
    rt.close()
    counts.report()


def callback_server(store_dir: Path, task: str, robot: str, listen: str, zenoh_config: Path | None = None) -> None:
    """Serve ``policylib/<robot>/act`` from a zenoh queryable callback (no act thread) until SIGTERM.

    :param store_dir: the store.
    :param task: the task to serve.
    :param robot: the robot id of the key expression.
    :param listen: the Zenoh endpoint to listen on.
    :param zenoh_config: a zenoh configuration file loaded first.
    """
    import zenoh

    from policylib.serve import protocol
    from policylib.serve.zconfig import build_config, open_session

    rt, counts = _runtime(store_dir, task), _Counts()
    key = zenoh.KeyExpr(protocol.key(robot, protocol.ACT))
    limit, decode = protocol.MAX_PAYLOAD[protocol.ACT], protocol.decode_act
    encoder = [protocol.ActReplyEncoder("", "")]  # replaced on the first act of each adapter

    def on_query(query: Any) -> None:
        try:
            payload = query.payload
            if payload is None:
                raise protocol.BadRequest('act needs a payload: {"obs": <float32 bin>}')
            if len(payload) > limit:
                protocol.check_size(protocol.ACT, len(payload))
            obs, seq, want = decode(payload.to_bytes())
            r = rt.act(obs, want)
            enc = encoder[0]
            if r.digest is not enc.adapter or r.task is not enc.task:
                enc = encoder[0] = protocol.ActReplyEncoder(r.task, r.digest)
            query.reply(key, enc(r.action, seq))
            counts.served += 1
        except Exception as e:
            counts.errors += 1
            with contextlib.suppress(Exception):  # the querier may be gone
                query.reply_err(protocol.error_payload(e)[1])

    with open_session(build_config("peer", listen=[listen], config_file=zenoh_config)) as session:
        session.declare_queryable(key, on_query)
        _wait_sigterm()
    rt.close()
    counts.report()


# --------------------------------------------------------------------------- clients


def _actions(reply: bytes) -> np.ndarray:
    """The action of a websocket or gRPC reply.

    :raises ServiceError: the server replied with an error.
    :raises BadReply: the reply holds no action.
    """
    m = unpackb(reply)
    if not isinstance(m, dict):
        raise BadReply(f"a peer replied {type(m).__name__}, not a map")
    if "error" in m:
        raise ServiceError(f"the peer server failed: {m['error']}")
    if "actions" not in m:
        raise BadReply("a peer reply without actions")
    return m["actions"]


class WebsocketPeer:
    """The controller side of :func:`websocket_server` (``websockets.sync.client``, as openpi's client).

    :param port: the server's port.
    :param host: the server's address.
    :param timeout: seconds to wait for the server to accept the connection.
    :raises ServiceTimeout: no connection within ``timeout``.
    """

    def __init__(self, port: int, host: str = "127.0.0.1", timeout: float = CONNECT_TIMEOUT_S) -> None:
        from websockets.sync.client import connect

        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ws = connect(f"ws://{host}:{port}", compression=None, max_size=None)
                break
            except OSError:  # the server is still starting
                if time.monotonic() >= deadline:
                    raise ServiceTimeout(f"no websocket server on {host}:{port} within {timeout:g} s") from None
                time.sleep(0.1)
        self.metadata = unpackb(self.ws.recv(timeout=REPLY_TIMEOUT_S))

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action for one observation."""
        self.ws.send(packb({"obs": obs}))
        return _actions(self.ws.recv(timeout=REPLY_TIMEOUT_S))

    def echo(self, message: bytes) -> bytes:
        """Send a ready-made message and return the reply's bytes, undecoded (the echo's round trip)."""
        self.ws.send(message)
        return self.ws.recv(timeout=REPLY_TIMEOUT_S)

    def close(self) -> None:
        self.ws.close()


class GrpcPeer:
    """The controller side of :func:`grpc_server` (an insecure channel and one unary callable).

    :param port: the server's port.
    :param host: the server's address.
    :param timeout: seconds to wait for the channel to become ready.
    :raises ServiceTimeout: not ready within ``timeout``.
    """

    def __init__(self, port: int, host: str = "127.0.0.1", timeout: float = CONNECT_TIMEOUT_S) -> None:
        import grpc

        self.channel = grpc.insecure_channel(f"{host}:{port}")
        try:
            grpc.channel_ready_future(self.channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            self.channel.close()
            raise ServiceTimeout(f"no gRPC server on {host}:{port} within {timeout:g} s") from None
        self._act = self.channel.unary_unary(GRPC_METHOD)  # no serializers: bytes in, bytes out

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action for one observation."""
        return _actions(self._act(packb({"obs": obs}), timeout=REPLY_TIMEOUT_S))

    def close(self) -> None:
        self.channel.close()


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.peers websocket|grpc|callback --store DIR --task T ...`` (started by the bench)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.peers", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("websocket", "grpc", "callback"):
        s = sub.add_parser(name)
        s.add_argument("--store", type=Path, required=True)
        s.add_argument("--task", required=True)
        if name == "websocket":
            s.add_argument("--echo", action="store_true", help="the websocket floor: ready-made replies, no act")
        if name == "callback":
            s.add_argument("--robot", required=True)
            s.add_argument("--listen", required=True, help="the Zenoh endpoint")
            s.add_argument("--zenoh-config", type=Path, default=None)
        else:
            s.add_argument("--port", type=int, required=True)
    args = p.parse_args(argv)
    if args.cmd == "websocket":
        websocket_server(args.store, args.task, args.port, echo=args.echo)
    elif args.cmd == "grpc":
        grpc_server(args.store, args.task, args.port)
    else:
        callback_server(args.store, args.task, args.robot, args.listen, args.zenoh_config)


if __name__ == "__main__":
    main()
