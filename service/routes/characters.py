"""The user's own characters: upload a GLB with ARKit-named (or rig-table-named) morph targets, then
`POST /v1/animations` with `character_id` returns that GLB animated by our weights (runtime/character.py).

Validation at upload is structural (pygltflib parse, bounds of every buffer view and accessor, limits, named and
matched morph targets): the service needs no node at request time. The Khronos validator runs in the tests, on
the animated GLBs we return (docs/integrations.md).
"""

from __future__ import annotations

import json

from fastapi import APIRouter, Depends, File, Form, Response, UploadFile
from pydantic import BaseModel, Field

from ..auth import require_owner
from ..blobs import stored_before_row
from ..deps import Services, services
from ..problems import ProblemError, not_found, problem_responses
from ..storage import CharacterRecord, new_id, now_iso
from ..uploads import read_upload

router = APIRouter(prefix="/v1/characters", tags=["characters"], responses=problem_responses(401))

from imitator.runtime.character import CharacterError, CharacterLimits, inspect_character  # noqa: E402 (numpy only)

LIMITS = CharacterLimits()


class CharacterOut(BaseModel):
    id: str
    name: str
    size_bytes: int
    meshes: int = Field(description="nodes whose mesh has morph targets")
    targets: list[str] = Field(description="every morph target name")
    driven: dict[str, str] = Field(description="target -> the table that matched it (arkit, cc4, metahuman, ...)")
    unmatched: list[str] = Field(description="targets nothing drives (they stay at weight 0)")
    head_node: str | None = Field(description="the node that takes the head rotation, if the rig has one")
    vertices: int
    created_at: str


class CharacterList(BaseModel):
    characters: list[CharacterOut]


def character_out(r: CharacterRecord) -> CharacterOut:
    info = json.loads(r.info)
    return CharacterOut(id=r.id, name=r.name, size_bytes=r.size_bytes, created_at=r.created_at, **info)


def load_character(svc: Services, owner: str, character_id: str) -> bytes:
    """The GLB of one of `owner`'s characters; 404 for anyone else's or an unknown id."""
    rec = svc.store.get_character(owner, character_id)
    data = svc.blobs.get_bytes(rec.blob_key) if rec is not None else None
    if data is None:
        raise ProblemError(404, "unknown-character", f"unknown character {character_id!r}", "Unknown character")
    return data


@router.post(
    "",
    status_code=201,
    response_model=CharacterOut,
    summary="Upload your character (GLB with ARKit-named morph targets)",
    description=f"`glb`: a binary glTF 2.0 file of at most {LIMITS.max_bytes >> 20} MB, its data in its own binary "
    f"chunk, at most {LIMITS.max_meshes} meshes, {LIMITS.max_targets} morph targets per mesh and "
    f"{LIMITS.max_vertices} vertices; its morph targets named (mesh.extras.targetNames) with ARKit names in any "
    "case or the rig tables' names (CC4, MetaHuman, VRoid, Ready Player Me). 422 otherwise, with the reason.",
    responses=problem_responses(413, 422),
)
def create_character(
    response: Response,
    glb: UploadFile = File(..., description="the character's GLB"),
    name: str | None = Form(None, max_length=200, description="a label (default: the file name)"),
    owner: str = Depends(require_owner),
    svc: Services = Depends(services),
) -> CharacterOut:
    data = read_upload(glb, LIMITS.max_bytes, "character GLB")
    try:
        info = inspect_character(data, LIMITS)
    except CharacterError as e:
        raise ProblemError(422, "invalid-character", f"glb: {e}", "Unusable character") from None
    cid = new_id()
    key = f"characters/{cid}.glb"
    with stored_before_row(svc.blobs, key):  # the row's insert fails (a database outage): the file goes too
        svc.blobs.put_bytes(key, data)
        rec = svc.store.create_character(
            CharacterRecord(
                id=cid,
                owner=owner,
                name=(name or glb.filename or "character").strip()[:200] or "character",
                size_bytes=len(data),
                blob_key=key,
                info=json.dumps(info.summary()),
                created_at=now_iso(),
            )
        )
    response.headers["Location"] = f"/v1/characters/{cid}"
    return character_out(rec)


@router.get("", response_model=CharacterList, summary="Your characters")
def list_characters(owner: str = Depends(require_owner), svc: Services = Depends(services)) -> CharacterList:
    return CharacterList(characters=[character_out(r) for r in svc.store.list_characters(owner)])


@router.get("/{character_id}", response_model=CharacterOut, responses=problem_responses(404))
def get_character(
    character_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)
) -> CharacterOut:
    rec = svc.store.get_character(owner, character_id)
    if rec is None:
        raise not_found("character")
    return character_out(rec)


@router.delete("/{character_id}", status_code=204, response_class=Response, responses=problem_responses(404))
def delete_character(
    character_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)
) -> Response:
    rec = svc.store.get_character(owner, character_id)
    if rec is None:
        raise not_found("character")
    svc.blobs.delete(rec.blob_key)  # the file first: when it cannot go (503) the row stays, and a retry finishes
    if svc.store.delete_character(owner, character_id) is None:
        raise not_found("character")
    return Response(status_code=204)
