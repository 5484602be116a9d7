"""Symmetry transformations of an object model, as the BOP toolkit defines them (misc.get_symmetry_transformations).

A symmetry (R, t) maps the model onto itself: the pose T and the pose T @ [R | t] look the same. The set is
built from `models_info.json`:
- the identity plus every 4x4 of `symmetries_discrete`;
- each continuous symmetry {axis, offset} discretised into ceil(pi / max_sym_disc_step) rotations about the
  axis through `offset`, so that the vertex farthest from the axis moves at most max_sym_disc_step x diameter
  between two consecutive rotations (it lies within diameter / 2 of the axis);
- every discrete one composed with every discretised continuous one: (Rc Rd, Rc td + tc).

Units are those of `model_info` (the BOP reader converts them to metres). Pure NumPy, float64.
"""
import numpy as np

MAX_SYM_DISC_STEP = 0.01  # bop_toolkit's eval_bop19_pose default


def axis_angle_matrix(axis, angle):
  """Rotation by `angle` radians about `axis` ([3], any length > 0); returns [3, 3] float64 (Rodrigues)."""
  axis = np.asarray(axis, np.float64)
  axis = axis / np.sqrt(np.dot(axis, axis))
  cos, sin = np.cos(angle), np.sin(angle)
  cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
  return cos * np.eye(3) + (1.0 - cos) * np.outer(axis, axis) + sin * cross


def symmetry_transformations(model_info, max_sym_disc_step=MAX_SYM_DISC_STEP):
  """Returns (R [K, 3, 3], t [K, 3]) float64, the symmetries of one model; the identity comes first.

  model_info: one entry of models_info.json (keys `symmetries_discrete`: list of 16 row-major values,
    `symmetries_continuous`: list of {axis: [3], offset: [3]}; both optional).
  max_sym_disc_step: the largest move between consecutive discretised rotations, as a fraction of the diameter.
  """
  discrete = [np.eye(4)]
  for values in model_info.get('symmetries_discrete', []):
    discrete.append(np.reshape(np.asarray(values, np.float64), (4, 4)))

  continuous = []
  for sym in model_info.get('symmetries_continuous', []):
    offset = np.asarray(sym['offset'], np.float64)
    steps = int(np.ceil(np.pi / max_sym_disc_step))
    for i in range(steps):
      rot = axis_angle_matrix(sym['axis'], i * 2.0 * np.pi / steps)
      continuous.append((rot, offset - rot @ offset))

  rotations, translations = [], []
  for d in discrete:
    if not continuous:
      rotations.append(d[:3, :3])
      translations.append(d[:3, 3])
    for rot, trans in continuous:
      rotations.append(rot @ d[:3, :3])
      translations.append(rot @ d[:3, 3] + trans)
  return np.stack(rotations), np.stack(translations)
