"""A robot's side of the registry: read a ref, fetch an object in bounded chunks, check it.

:class:`RegistryClient` asks the registry's queryables (:mod:`policylib.serve.protocol.registry`)
and takes the first answer, from whichever replica gives it. :meth:`RegistryClient.fetch`
asks for an object chunk by chunk, each chunk by its offset, every chunk bounded
(:data:`~policylib.serve.protocol.registry.MAX_CHUNK`) and the whole transfer bounded by
:data:`~policylib.serve.protocol.registry.MAX_OBJECT` and by one deadline. It abandons a
transfer that

- announces an object above the bound, or a size other than the ref's (``corrupt_adapter``);
- sends a chunk of another object, at another offset, or longer or shorter than asked
  (``corrupt_adapter``);
- ends in bytes whose sha256 is not the digest asked for (``corrupt_adapter``);
- stalls: no chunk before the deadline (``registry_unreachable``).

Nothing is stored here: the bytes are only returned once they hash to the digest. What a
robot does with them (the checks of ``adapters/add``, the trust policy, storing, the select)
is :mod:`policylib.serve.registry_select`.
"""

from __future__ import annotations

import hashlib
import logging
import time
from typing import Any

import zenoh

from policylib.errors import AdapterError, RegistryUnreachable, ServiceError
from policylib.serve import protocol, zconfig
from policylib.serve.client import SessionUser
from policylib.serve.protocol import registry as rp

logger = logging.getLogger(__name__)

__all__ = ["DEFAULT_FETCH_DEADLINE", "RegistryClient"]

#: Default deadline of one fetch (every chunk of one object), in seconds.
DEFAULT_FETCH_DEADLINE = 30.0
#: Seconds a ref or signatures query waits for a registry (a query nothing serves ends sooner).
LOOKUP_TIMEOUT = 5.0
#: Seconds after a lookup's first empty answer during which it is asked again: a route that is
#: still being set up (a session just opened, a queryable just reconnected) can answer empty,
#: at once or after a while. A chunk of a fetch is asked again up to the fetch's deadline.
EMPTY_ANSWER_GRACE = 1.0
#: zenoh's own error payload for a query that a reached queryable did not answer in time.
_ZENOH_TIMEOUT = b"Timeout"


class RegistryClient(SessionUser):
    """Queries the registry keys over one zenoh session.

    :param config: the zenoh config of a session of its own (ignored with ``session``).
    :param session: an open session to share (not closed by :meth:`close`).
    """

    def request(self, endpoint: str, payload: bytes, timeout: float, grace: float = EMPTY_ANSWER_GRACE) -> bytes:
        """The first answer of a registry to one query, asked again for ``grace`` s after an empty answer.

        :raises ServiceError: the registry's error reply (``Remote*`` of its code).
        :raises RegistryUnreachable: no registry answered within ``timeout``.
        """
        key = rp.registry_key(endpoint)
        t0 = time.monotonic()
        first_empty = None
        while True:
            data = self._query_once(key, payload, max(0.01, timeout - (time.monotonic() - t0)))
            if data is not None:
                return data
            now = time.monotonic()
            first_empty = first_empty or now
            waited = now - t0
            if waited >= timeout or now - first_empty >= grace:
                break
            time.sleep(0.05)  # an empty answer after a route change (zenoh#2767): ask again
        why = "no registry is reachable" if waited < 0.9 * timeout else "the registry stalled"
        raise RegistryUnreachable(f"no answer on {key} within {waited:.2f} s ({why})")

    def _query_once(self, key: str, payload: bytes, timeout: float) -> bytes | None:
        """The first ok answer of one query, or ``None`` when none came."""
        try:
            replies = self.session.get(
                key, payload=payload, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE
            )  # each reply as it comes: a replica's answer is as good as any
            for reply in replies:
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
                err = reply.err.payload.to_bytes()
                if err != _ZENOH_TIMEOUT:
                    raise protocol.decode_error(err)
        except zenoh.ZError as e:
            raise RegistryUnreachable(f"cannot query {key}: {zconfig.clean_message(str(e))}") from None
        return None

    def _ask(self, endpoint: str, message: Any, timeout: float, grace: float = EMPTY_ANSWER_GRACE) -> Any:
        data = self.request(endpoint, rp.encode_message(message), timeout, grace)
        try:
            return rp.decode_registry_reply(endpoint, data)
        except protocol.BadReply as e:
            raise AdapterError(str(e)) from None

    def ref(self, task: str, timeout: float = LOOKUP_TIMEOUT) -> rp.RefReply:
        """The registry's ref of ``task``.

        :raises RemoteUnknownTask: the registry has no ref for it.
        :raises RegistryUnreachable: no registry answered.
        :raises AdapterError: a malformed reply, or a ref of another task.
        """
        ref = self._ask(rp.REF, rp.RefRequest(task=task), timeout)
        if ref.task != task:
            raise AdapterError(f"the registry answered the ref of {ref.task!r} to a query for {task!r}")
        return ref

    def signatures(self, digest: str, timeout: float = LOOKUP_TIMEOUT) -> list[bytes]:
        """The signature documents the registry holds for an adapter (possibly none).

        :raises RegistryUnreachable: no registry answered.
        """
        reply = self._ask(rp.SIGNATURES, rp.SignaturesRequest(digest=digest), timeout)
        if reply.digest != digest:
            raise AdapterError(f"the registry answered the signatures of {reply.digest} to a query for {digest}")
        return list(reply.signatures)

    def fetch(self, digest: str, size: int, deadline_s: float = DEFAULT_FETCH_DEADLINE) -> bytes:
        """The bytes of object ``digest`` of ``size`` bytes, verified, fetched before ``deadline_s``.

        :raises AdapterError: a size above the bound, or a transfer that lies (see the module docstring).
        :raises RegistryUnreachable: no chunk came before the deadline.
        :raises ServiceError: a registry's error reply (for example a corrupt object in its store).
        """
        if not 0 < size <= rp.MAX_OBJECT:
            raise AdapterError(f"the registry announces {digest} as {size} bytes; a robot fetches 1..{rp.MAX_OBJECT}")
        t0 = time.monotonic()
        end = t0 + deadline_s
        buf = bytearray()
        while len(buf) < size:
            left = end - time.monotonic()
            if left <= 0:
                raise RegistryUnreachable(
                    f"the fetch of {digest} missed its {deadline_s:g} s deadline after {len(buf)} of {size} bytes"
                    " (a stalled transfer); the previous task keeps serving"
                )
            want = min(rp.MAX_CHUNK, size - len(buf))
            try:
                # a registry that gave the ref is there: an empty answer is asked again up to the deadline
                c = self._ask(rp.OBJECT, rp.ChunkRequest(digest=digest, offset=len(buf), length=want), left, left)
            except RegistryUnreachable as e:
                raise RegistryUnreachable(f"{e} after {len(buf)} of {size} bytes of {digest}") from None
            except ServiceError as e:
                raise AdapterError(f"the registry refused {digest} at offset {len(buf)}: {e}") from None
            if c.digest != digest or c.size != size or c.offset != len(buf):
                raise AdapterError(
                    f"the registry sent a chunk of {c.digest} ({c.size} bytes) at offset {c.offset}, "
                    f"asked for {digest} ({size} bytes) at offset {len(buf)}"
                )
            if not 0 < len(c.data) <= want:
                raise AdapterError(f"the registry sent {len(c.data)} bytes of {digest}, asked for {want}")
            buf += c.data
        got = "sha256:" + hashlib.sha256(buf).hexdigest()
        if got != digest:
            raise AdapterError(f"the {size} bytes fetched hash to {got}, not {digest}; nothing was stored")
        logger.info("fetched %s (%d bytes) in %.3f s", digest, size, time.monotonic() - t0)
        return bytes(buf)
