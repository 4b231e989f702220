"""Bearer-token authentication for every RPC, as a gRPC server interceptor.

Clients send metadata ``authorization: Bearer <token>``. A call without a valid token is answered
UNAUTHENTICATED before its request message is even parsed (the deny handler takes raw bytes).
"""

from __future__ import annotations

import hmac
from collections.abc import Callable, Iterable

import grpc

from onboard.cloud.tokens import read_tokens

__all__ = ["TokenAuthInterceptor", "read_tokens"]


class TokenAuthInterceptor(grpc.ServerInterceptor):
    def __init__(self, tokens: Iterable[str], on_reject: Callable[[], None] | None = None):
        self._tokens = [t.encode() for t in tokens]
        if not self._tokens:
            raise ValueError("no tokens given")
        self._on_reject = on_reject
        self._deny = grpc.unary_unary_rpc_method_handler(self._abort)

    def _valid(self, header: str | None) -> bool:
        if not header or not header.startswith("Bearer "):
            return False
        given = header[len("Bearer "):].strip().encode()
        ok = False
        for token in self._tokens:  # constant time, and no early exit on a match
            ok |= hmac.compare_digest(given, token)
        return ok

    def intercept_service(self, continuation, handler_call_details):
        header = None
        for key, value in handler_call_details.invocation_metadata or ():
            if key == "authorization":
                header = value if isinstance(value, str) else None
                break
        if self._valid(header):
            return continuation(handler_call_details)
        if self._on_reject:
            self._on_reject()
        return self._deny

    @staticmethod
    def _abort(request: bytes, context: grpc.ServicerContext):
        context.abort(grpc.StatusCode.UNAUTHENTICATED,
                      "missing or invalid bearer token: send metadata "
                      "'authorization: Bearer <token>'")
