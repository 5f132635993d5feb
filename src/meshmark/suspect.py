"""Bring a suspect into the welded original's frame and indexing: the key-independent first step
of non-blind detection (DESIGN.md detection step 1).

The suspect is registered onto the original (similarity transform, ``registration.py``). A copy
with the file's own connectivity while the original has duplicate vertices (UV seams, STL soups)
is registered on the file's mesh, its smoothing fitted there (a smoothing opens seams the welded
mesh does not have), and it is then welded as the original was. A copy whose triangles are the
original's with the vertices renumbered and the faces stored in another order (what many file
converters write) is put back into the original's vertex order once registered
(``correspondence.py``), its faces kept in its own order (the two-step smoother's output
depends on it).
"""
from __future__ import annotations

import numpy as np

from .affine import fit_affine
from .correspondence import Triangles, match_vertices
from .geometry import Welded, same_array
from .registration import register, shared_targets
from .smoothing import cancel_smoothing, two_step_changes

def no_registration():
    """The registration report of a suspect read as it is (a fresh dict each time)."""
    return {"rotation_degrees": 0.0, "scale": 1.0, "translation": [0.0, 0.0, 0.0], "rms": None, "overlap": None}


def prepare_suspect(suspect_vertices, suspect_faces, original_vertices, original_faces, welded=None, *,
                    registration=True):
    """The suspect in the welded original's frame and indexing: the registered pose of
    :func:`suspect_poses`, without the poses a symmetry of the original allows as well."""
    return suspect_poses(suspect_vertices, suspect_faces, original_vertices, original_faces, welded,
                         registration=registration, symmetric=False)[0]


def _similarity_report(transform, reg):
    return {
        "rotation_degrees": float(transform.angle_degrees),
        "scale": float(transform.scale),
        "translation": [float(t) for t in transform.translation],
        "rms": float(reg.rms),
        "overlap": float(reg.overlap),
    }


def suspect_poses(suspect_vertices, suspect_faces, original_vertices, original_faces, welded=None, *,
                  registration=True, symmetric=True):
    """The suspect in the welded original's frame and indexing, in every pose that fits.

    The first pose is the registration. When the original maps onto itself under a rotation
    (a box, a plate, a part with a two-fold axis), the suspect fits equally well turned by it,
    and geometry cannot tell which pose carries the mark: with ``symmetric`` those poses follow
    (:func:`meshmark.registration.symmetric_alternatives`), each with ``symmetric_pose`` (its
    number, from 1) in its report, for the detector to try them all.

    Parameters
    ----------
    suspect_vertices, suspect_faces, original_vertices, original_faces : arrays
    welded : Welded, optional
        The original welded (:meth:`meshmark.geometry.Welded.of`), when already known.
    registration : bool
        Register the suspect (turn off only when it is known to be in the original's frame): a
        similarity, or an affine map when the data says the map is not a similarity
        (:func:`meshmark.affine.fit_affine`; the report then has ``model: "affine"``).

    Returns
    -------
    list of (vertices, faces, registration report, share of the change the seamed fit took out
    or None); for :func:`prepare_suspect`, the one tuple
    """
    welded = welded or Welded.of(original_vertices, original_faces)
    reference = (welded.vertices, welded.faces)
    seamed = (len(welded.vertices) < len(original_vertices) and len(suspect_vertices) == len(original_vertices)
              and same_array(suspect_faces, original_faces))
    if seamed:
        reference = (original_vertices, original_faces)
    # The same triangles wound the other way (a mirrored copy keeps its faces facing out that
    # way) are the same correspondence: read them as the original's.
    if (suspect_faces is not reference[1] and len(suspect_vertices) == len(reference[0])
            and np.shape(suspect_faces) == np.shape(reference[1])
            and np.array_equal(np.asarray(suspect_faces)[:, ::-1], reference[1])):
        suspect_faces = reference[1]
    poses = [(suspect_vertices, suspect_faces, no_registration())]
    if registration:
        with shared_targets():  # the original prepared once for both fits
            reg = register(suspect_vertices, suspect_faces, *reference, symmetric=symmetric)
            affine = fit_affine(suspect_vertices, suspect_faces, *reference, reg.transform)
        if affine.transform is None:
            poses = [(reg.transform.apply(suspect_vertices), suspect_faces, _similarity_report(reg.transform, reg))]
            for number, transform in enumerate(reg.alternatives if symmetric else (), start=1):
                poses.append((transform.apply(suspect_vertices), suspect_faces,
                              {**_similarity_report(transform, reg), "symmetric_pose": number}))
        else:
            suspect_vertices = affine.transform.apply(suspect_vertices)
            if np.linalg.det(affine.transform.matrix) < 0 and suspect_faces is not reference[1]:
                suspect_faces = np.asarray(suspect_faces)[:, ::-1]  # mirrored back: faces turn inside out
            report = {**affine.transform.report(), "rms": float(affine.affine_rms),
                      "similarity_rms": float(affine.similarity_rms), "overlap": float(reg.overlap)}
            poses = [(suspect_vertices, suspect_faces, report)]
    if not seamed:
        # Renumbered copies of the welded original (each pose on its own), or of the file's seamed
        # mesh (every pose, then read as a seamed copy below).
        poses, matched = _in_original_order(poses, *reference)
        if not matched and len(welded.vertices) < len(original_vertices):
            renumbered, matched = _in_original_order(poses, original_vertices, original_faces)
            if matched == len(poses):
                poses, seamed = renumbered, True
    if not seamed:
        return [(vertices, faces, report, None) for vertices, faces, report in poses]
    out = []
    for vertices, faces, report in poses:
        # The file's faces in the suspect's own order, when renumbered: the two-step columns in that order.
        two_step = (None if same_array(faces, original_faces)
                    else lambda faces=faces: two_step_changes(original_vertices, faces))
        fit = cancel_smoothing(vertices, original_vertices, original_faces, two_step=two_step)
        out.append((welded.merge(fit.vertices), welded.faces, report, fit.explained if fit.applied else None))
    return out


def _in_original_order(poses, reference_vertices, reference_faces):
    """The poses, each put into the reference's vertex order when it is the reference's triangles
    renumbered (:func:`meshmark.correspondence.match_vertices`), its faces renamed in its own order
    (the reference's own array when that is its order), and how many were."""
    wanted = [len(vertices) == len(reference_vertices) and np.shape(faces) == np.shape(reference_faces)
              and not (faces is reference_faces or same_array(faces, reference_faces)) for vertices, faces, _ in poses]
    if not any(wanted):
        return poses, 0
    from scipy.spatial import cKDTree  # loaded when a copy may be renumbered

    triangles, trees = Triangles(reference_faces, len(reference_vertices)), []

    def tree():  # made once, and only for a pose whose vertices were renumbered
        if not trees:
            trees.append(cKDTree(reference_vertices, balanced_tree=False, compact_nodes=False))
        return trees[0]

    out, matched = [], 0
    for pose, want in zip(poses, wanted):
        vertices, faces, report = pose
        match = match_vertices(vertices, faces, reference_vertices, reference_faces, reference=triangles,
                               tree=tree) if want else None
        if match is None:
            out.append(pose)
            continue
        faces = reference_faces if same_array(match.faces, reference_faces) else match.faces
        out.append((np.asarray(vertices)[match.order], faces, {**report, "renumbered": not match.identity}))
        matched += 1
    return out, matched
