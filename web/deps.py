"""Dependencies as Annotated aliases."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from daq_service.service import Service

_bearer = HTTPBearer(auto_error=False, description="the token printed at start, or --token / DAQ_TOKEN")


def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


def require_token(
    service: ServiceDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """Mutating endpoints: ``Authorization: Bearer <token>``, compared in constant time."""
    if credentials is None or not secrets.compare_digest(credentials.credentials.encode(), service.token.encode()):
        raise HTTPException(
            401, "a valid token is needed: Authorization: Bearer <token>", headers={"WWW-Authenticate": "Bearer"}
        )


Authorized = Depends(require_token)
