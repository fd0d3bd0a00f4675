"""Render profiles: what the offscreen cameras draw, named so that frames of two profiles never mix.

A profile changes pixels only, never physics: the simulated model, its contacts and every sim
state are the same under each, so a demo's recorded states replay identically under any profile.
But a policy trained on embeddings of frames drawn one way sees different inputs when its
rollouts are drawn another way, so the profile is part of what an image embedding means:
``embedding_source_id`` folds it into the image-encoder id that the store, the checkpoint and
every rollout already compare (a store refuses a demo of another profile, a rollout refuses a
checkpoint trained on another profile, exactly as they refuse another encoder).

- ``full``: the package's meshes as they are (every frame recorded before profiles existed).
- ``lowpoly``: every visual-only mesh (no contacts: ``contype == conaffinity == 0``) above
  ``LOWPOLY_MAX_FACES`` triangles is drawn from a quadric-edge-collapse simplification of it to
  that many triangles.  LIBERO's visual meshes hold ~240-310k triangles per scene (a scanned
  basket alone 66k) for 128x128 cameras, and on the CPU renderer (Mesa llvmpipe) the geometry,
  not the pixels, is what a rendered step costs (benchmarks/rollout_throughput.py,
  benchmarks/render_settings.py; docs/experts.md, "Render profiles").

Only the GPU-side copy of a mesh changes: the simplified triangles are uploaded into the render
context, and the model's own arrays are put back at once.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import fast_simplification
import mujoco
import numpy as np

from pipeline.core.errors import ValidationError
from pipeline.core.modes import RenderProfile

#: Triangle budget of one visual mesh under ``lowpoly``.  Part of the profile's id: another budget
#: is another profile.
LOWPOLY_MAX_FACES = 4000

_RENDER_TAG = "+render:"


def render_profile_id(profile: RenderProfile | str) -> str:
    """The name recorded with frames of ``profile`` (demo files, store, checkpoints)."""
    profile = RenderProfile(profile)
    if profile is RenderProfile.FULL:
        return "full"
    return f"lowpoly-{LOWPOLY_MAX_FACES}"


def profile_from_id(profile_id: str) -> RenderProfile:
    """The profile whose recorded name is ``profile_id`` (the inverse of ``render_profile_id``)."""
    for profile in RenderProfile:
        if render_profile_id(profile) == profile_id:
            return profile
    known = ", ".join(render_profile_id(p) for p in RenderProfile)
    raise ValidationError(f"no render profile is recorded as {profile_id!r} (this version knows {known})")


def embedding_source_id(image_encoder_id: str, profile_id: str) -> str:
    """The id of "frames drawn under ``profile_id``, embedded by ``image_encoder_id``".

    ``full`` leaves the encoder id as it is, so every store, checkpoint and cached episode made
    before profiles existed keeps its id; any other profile is appended (``<encoder>+render:<id>``).
    """
    if profile_id == "full":
        return image_encoder_id
    return f"{image_encoder_id}{_RENDER_TAG}{profile_id}"


def split_embedding_source_id(source_id: str) -> tuple[str, str]:
    """``(image_encoder_id, profile_id)`` of an ``embedding_source_id``."""
    encoder_id, sep, profile_id = source_id.partition(_RENDER_TAG)
    return encoder_id, (profile_id if sep else "full")


def profile_of_generation(generation: dict) -> str:
    """The render profile id of a demo file's ``generation`` settings (``full`` when it predates them)."""
    return str(generation.get("render_profile", "full"))


@dataclass(frozen=True)
class SimplifiedMesh:
    """A mesh's simplified triangles, indexed like MuJoCo's mesh arrays (relative to the mesh)."""

    vertices: np.ndarray  #: (V', 3) float32, V' <= the mesh's vertex count
    faces: np.ndarray  #: (F', 3) int32 into ``vertices``
    face_normals: np.ndarray  #: (F', 3) int32 into the mesh's normals
    face_texcoords: np.ndarray | None  #: (F', 3) int32 into the mesh's texcoords, None if untextured


_CACHE: dict[tuple[str, int], SimplifiedMesh | None] = {}


def simplify_triangles(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_normals: np.ndarray,
    face_texcoords: np.ndarray | None,
    max_faces: int,
) -> SimplifiedMesh | None:
    """Quadric edge collapse of one mesh to at most ~``max_faces`` triangles; None if it has no more.

    MuJoCo keeps meshes as triangle soups with a normal and a texcoord index per face corner, so
    corners at one position are first welded into one vertex (the simplifier needs the
    connectivity).  Every triangle that survives the collapse is one of the original triangles
    with moved corners: it keeps that triangle's normal and texcoord indices, corner by corner.
    Deterministic: the same mesh gives the same triangles.
    """
    if max_faces < 4:
        raise ValidationError(f"max_faces must be >= 4; got {max_faces}")
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if len(faces) <= max_faces:
        return None
    _, first, weld = np.unique(np.round(vertices, 7), axis=0, return_index=True, return_inverse=True)
    welded = weld.reshape(-1)[faces]
    proper = (welded[:, 0] != welded[:, 1]) & (welded[:, 1] != welded[:, 2]) & (welded[:, 0] != welded[:, 2])
    source = np.nonzero(proper)[0]
    if len(source) <= max_faces:  # welding alone left no more than the budget
        return None
    points = vertices[first]
    _, _, collapses = fast_simplification.simplify(
        points, welded[source].astype(np.int32), target_count=max_faces, return_collapses=True)
    new_points, new_faces, mapping = fast_simplification.replay_simplification(
        points.astype(np.float32), welded[source].astype(np.int32), collapses)
    new_faces = np.asarray(new_faces, np.int64)
    if len(new_faces) >= len(faces):
        return None
    # The donor of each new triangle: an original triangle whose corners map onto its corners.
    mapped = np.asarray(mapping, np.int64)[welded[source]]
    n = max(int(len(new_points)), 1)

    def keys(tri: np.ndarray) -> np.ndarray:
        s = np.sort(tri, axis=1)
        return (s[:, 0] * n + s[:, 1]) * n + s[:, 2]

    donor_keys, donor_at = np.unique(keys(mapped), return_index=True)
    new_keys = keys(new_faces)
    pos = np.clip(np.searchsorted(donor_keys, new_keys), 0, len(donor_keys) - 1)
    found = donor_keys[pos] == new_keys
    new_faces, donors = new_faces[found], source[donor_at[pos[found]]]
    donor_rows = mapped[donor_at[pos[found]]]
    # corner c of a new triangle is corner perm[c] of its donor
    perm = (new_faces[:, :, None] == donor_rows[:, None, :]).argmax(axis=2)
    normals = np.take_along_axis(np.asarray(face_normals, np.int64)[donors], perm, axis=1)
    texcoords = None
    if face_texcoords is not None:
        texcoords = np.take_along_axis(np.asarray(face_texcoords, np.int64)[donors], perm, axis=1)
    return SimplifiedMesh(
        vertices=np.asarray(new_points, np.float32),
        faces=new_faces.astype(np.int32),
        face_normals=normals.astype(np.int32),
        face_texcoords=None if texcoords is None else texcoords.astype(np.int32),
    )


def _mesh_arrays(model: mujoco.MjModel, mesh: int):
    va, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    fa, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    textured = model.mesh_texcoordadr[mesh] >= 0
    return (model.mesh_vert[va:va + nv], model.mesh_face[fa:fa + nf], model.mesh_facenormal[fa:fa + nf],
            model.mesh_facetexcoord[fa:fa + nf] if textured else None)


def _simplified(model: mujoco.MjModel, mesh: int, max_faces: int) -> SimplifiedMesh | None:
    verts, faces, normals, texcoords = _mesh_arrays(model, mesh)
    digest = hashlib.sha256()
    for a in (verts, faces, normals, texcoords):
        digest.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    key = (digest.hexdigest(), max_faces)
    if key not in _CACHE:  # the robot's meshes recur in every task's env of a worker
        _CACHE[key] = simplify_triangles(verts, faces, normals, texcoords, max_faces)
    return _CACHE[key]


def visual_only_meshes(model: mujoco.MjModel) -> list[int]:
    """Mesh ids drawn only by geoms that take part in no contact (sorted, unique)."""
    collide, visual = set(), set()
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mesh = int(model.geom_dataid[g])
        (collide if (model.geom_contype[g] or model.geom_conaffinity[g]) else visual).add(mesh)
    return sorted(visual - collide)


def upload_lowpoly_meshes(model: mujoco.MjModel, context: mujoco.MjrContext, max_faces: int) -> dict[str, int]:
    """Upload simplified copies of the visual-only meshes above ``max_faces`` into ``context``.

    The GL context of ``context`` must be current.  The model's arrays are changed only for the
    upload and restored before returning (also on error), so physics never sees them.  Returns
    the triangle counts drawn before and after, over the meshes replaced.
    """
    before = after = replaced = 0
    for mesh in visual_only_meshes(model):
        simple = _simplified(model, mesh, max_faces)
        if simple is None:
            continue
        va, fa, nf = model.mesh_vertadr[mesh], model.mesh_faceadr[mesh], int(model.mesh_facenum[mesh])
        nv, k = len(simple.vertices), len(simple.faces)
        saved = (model.mesh_vert[va:va + nv].copy(), model.mesh_face[fa:fa + k].copy(),
                 model.mesh_facenormal[fa:fa + k].copy(), model.mesh_facetexcoord[fa:fa + k].copy()
                 if simple.face_texcoords is not None else None)
        try:
            model.mesh_vert[va:va + nv] = simple.vertices
            model.mesh_face[fa:fa + k] = simple.faces
            model.mesh_facenormal[fa:fa + k] = simple.face_normals
            if simple.face_texcoords is not None:
                model.mesh_facetexcoord[fa:fa + k] = simple.face_texcoords
            model.mesh_facenum[mesh] = k
            mujoco.mjr_uploadMesh(model, context, mesh)
        finally:
            model.mesh_facenum[mesh] = nf
            model.mesh_vert[va:va + nv] = saved[0]
            model.mesh_face[fa:fa + k] = saved[1]
            model.mesh_facenormal[fa:fa + k] = saved[2]
            if saved[3] is not None:
                model.mesh_facetexcoord[fa:fa + k] = saved[3]
        before, after, replaced = before + nf, after + k, replaced + 1
    return {"meshes": replaced, "faces_before": before, "faces_after": after}
