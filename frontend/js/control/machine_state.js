// What the control page knows of the box: the worker's status (polled once a
// second) and the latest telemetry values (measured pose, loads, strokes, limits).

// The worker's phases, in the order of their codes in shared memory (worker/shared_state.py PHASES).
export const PHASES = ["idle", "balancing", "ramp", "converge", "hold", "mixed-iteration",
  "function-generator", "fault", "e-stop", "stopped", "watchdog-hold", "continuous"];
export const PRESSURES = ["off", "low", "high"];
// Bit k of ``limit_state``: a latched trip of this kind (control_worker/limits.py LimitKind order).
export const LIMIT_KINDS = ["actuator-stroke", "actuator-force", "cartesian-displacement", "cartesian-load",
  "command-increment", "following-error", "sensor", "kinematics", "actuator-command"];

const STATUS_PERIOD_MS = 1000;

/** The latched limit kinds in a ``limit_state`` bit set. */
export function latchedKinds(bits) {
  return LIMIT_KINDS.filter((_, k) => (Number(bits) >> k) & 1);
}

/**
 * The box's state for the panels: ``state.status`` (the worker's ``status``),
 * ``state.values`` (the latest telemetry, SI), ``state.limits`` (the limits in force,
 * read once from ``ctx.limitsPath``, box A's by default). ``onChange(cb)`` → unsubscribe; cb(state) after each status answer or
 * telemetry message. ``refresh()`` asks for the status now.
 */
export function createMachineState(ctx) {
  const listeners = new Set();
  const state = { status: null, statusError: "", values: {}, limits: null };
  let timer = null;
  let stopped = false;

  const notify = () => listeners.forEach((cb) => cb(state));

  async function refresh() {
    try {
      state.status = await ctx.sendCommand("status", {});
      state.statusError = "";
    } catch (error) {
      state.statusError = error.message || String(error);
    }
    if (!stopped) notify();
  }

  function poll() {
    timer = setTimeout(async () => {
      await refresh();
      if (!stopped) poll();
    }, STATUS_PERIOD_MS);
  }

  function onTelemetry(message) {
    const values = message && message.type === "sample" ? message.values : null;
    if (!values) return;
    Object.assign(state.values, values);
    notify();
  }

  async function loadLimits() {
    try {
      state.limits = await ctx.api.get(ctx.limitsPath ?? "/api/settings/limits");
    } catch (error) {
      state.limits = null;
    }
    notify();
  }

  const unsubscribe = ctx.live.subscribe(onTelemetry);
  if (ctx.live.latest) onTelemetry({ type: "sample", values: ctx.live.latest });
  refresh().then(() => { if (!stopped) poll(); });
  loadLimits();

  return {
    state,
    refresh,
    onChange(cb) {
      listeners.add(cb);
      return () => listeners.delete(cb);
    },
    /** The phase name: from telemetry when it is there, else from the status. */
    phase() {
      const code = state.values.phase;
      if (Number.isInteger(code) && PHASES[code]) return PHASES[code];
      return state.status ? state.status.phase : "";
    },
    close() {
      stopped = true;
      clearTimeout(timer);
      unsubscribe();
      listeners.clear();
    },
  };
}
