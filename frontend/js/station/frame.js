// A box's control point in the station's frame, as control_worker/station/frame.py computes
// it: placed by the rotation R of its axes and the position p of its control point, a box
// pose (t, Ψ) is the station pose (p + R·t, R·Ψ·Rᵀ), Ψ = Rz·Ry·Rx (control_worker/kinematics.py).

/** Ψ = Rz(rz)·Ry(ry)·Rx(rx) as rows. */
export function rotationMatrix(rx, ry, rz) {
  const [cx, sx, cy, sy, cz, sz] = [Math.cos(rx), Math.sin(rx), Math.cos(ry), Math.sin(ry), Math.cos(rz), Math.sin(rz)];
  return [
    [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
    [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
    [-sy, cy * sx, cy * cx],
  ];
}

/** The angles (rx, ry, rz) of a rotation, for |ry| < 90°. */
export function eulerAngles(r) {
  return [Math.atan2(r[2][1], r[2][2]), Math.asin(Math.max(-1, Math.min(1, -r[2][0]))), Math.atan2(r[1][0], r[0][0])];
}

const multiply = (a, b) => a.map((row) => [0, 1, 2].map((j) => row.reduce((sum, v, k) => sum + v * b[k][j], 0)));
const transpose = (a) => [0, 1, 2].map((i) => a.map((row) => row[i]));
const apply = (a, v) => a.map((row) => row.reduce((sum, x, k) => sum + x * v[k], 0));

/** A box pose (SI) as the station pose of its control point; `placement` {position_m, rotation_rad}. */
export function toStation(placement, pose) {
  const r = rotationMatrix(...placement.rotation_rad);
  const orientation = multiply(multiply(r, rotationMatrix(...pose.slice(3))), transpose(r));
  const moved = apply(r, pose.slice(0, 3));
  return [...placement.position_m.map((p, k) => p + moved[k]), ...eulerAngles(orientation)];
}
