// The station the dashboard serves: its boxes (GET /api/station, read at login and on every
// reconnection), a command to one box, and the station's e-stop. A station of one box is
// today's box: its commands take the shell's sockets (core/commands.js) and its E-STOP the
// e-stop's own socket. With several boxes a command to box B or C goes to
// POST /api/boxes/{box}/commands/{method}, and the shell's E-STOP stops every box at once
// (POST /api/station/estop, each box on its own thread of the backend's e-stop path).

import { api } from "./api.js";
import { sendCommand } from "./commands.js";

const listeners = new Set();

export const station = {
  /** Whether GET /api/station has answered since login (until then the box count is unknown). */
  known: false,
  /** The box ids, "A" first. */
  ids: ["A"],
  /** The station's name, clock and hold-all policy as last read ({name, clock, hold_all, coupled, specimen}). */
  summary: null,
  /** Several boxes: the selectors, the Station page's link and the station E-STOP show. */
  get multi() {
    return station.ids.length > 1;
  },
  /** Read the station's layout; listeners hear of a change of boxes. Errors are the caller's. */
  async load() {
    note(await api.get("/api/station"));
  },
  /** Take the layout from an overview already read (the Station page's poll). */
  note,
  /** `callback(station)` when the boxes change; returns an unsubscribe function. */
  onChange(callback) {
    listeners.add(callback);
    return () => listeners.delete(callback);
  },
  /** Forget the layout (logout). */
  forget() {
    station.known = false;
    station.summary = null;
    setIds(["A"]);
  },
};

function note(overview) {
  const { name, clock, hold_all: holdAll, coupled, specimen } = overview;
  station.summary = { name, clock, hold_all: holdAll, coupled, specimen };
  station.known = true;
  setIds(overview.boxes.map((box) => box.id));
}

function setIds(ids) {
  if (ids.join() === station.ids.join()) return;
  station.ids = ids;
  listeners.forEach((cb) => {
    try { cb(station); } catch (error) { console.error("a station listener failed", error); }
  });
}

/**
 * A worker command to one box of the station; resolves to that worker's result.
 * @param {string} box "A", "B" or "C"
 * @param {string} method e.g. "status", "step"
 * @param {object} [params]
 * @throws {ApiError}
 */
export async function boxCommand(box, method, params = {}) {
  if (box === "A") return sendCommand(method, params);
  const reply = await api.post(`/api/boxes/${encodeURIComponent(box)}/commands/${encodeURIComponent(method)}`,
    params);
  return reply.result;
}

/** The emergency stop of every box ({box: result}); throws when a box did not stop (the
 * others were stopped all the same). */
export async function stationEstop() {
  return (await api.post("/api/station/estop")).result;
}

/** What the shell's E-STOP sends: box A's e-stop on its own socket for a station known to be
 * of one box; otherwise (several boxes, or not read yet) the station's, which stops every box. */
export async function emergencyStopAll() {
  if (station.known && !station.multi) return sendCommand("estop");
  return stationEstop();
}
