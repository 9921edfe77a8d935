// Who is logged in and who holds control; pages ask it what the user may do.
// Controls that send commands carry data-needs="control" (or "admin", "operator"):
// the shell disables them while the answer here is no (the server refuses anyway).

const listeners = new Set();
const RANK = { viewer: 0, operator: 1, admin: 2 };

export const session = {
  /** {username, role} once logged in, else null. */
  user: null,
  /** The username holding control, or null when nobody does. */
  holder: null,
  /** Operator or admin, and holding control. */
  canControl() {
    return session.isOperator() && session.holder === session.user.username;
  },
  /** At least an operator (may claim control and e-stop). */
  isOperator() {
    return session.user !== null && RANK[session.user.role] >= RANK.operator;
  },
  isAdmin() {
    return session.user !== null && session.user.role === "admin";
  },
  isViewer() {
    return session.user !== null && session.user.role === "viewer";
  },
  /** Whether a control marked `data-needs=needs` may be used now. */
  allows(needs) {
    if (needs === "control") return session.canControl();
    if (needs === "admin") return session.isAdmin();
    if (needs === "operator") return session.isOperator();
    return true;
  },
  setUser(user) {
    session.user = user;
    listeners.forEach((cb) => cb(session));
  },
  setHolder(holder) {
    if (holder === session.holder) return;
    session.holder = holder;
    listeners.forEach((cb) => cb(session));
  },
  /** `callback(session)` when the user or the control holder changes; returns an unsubscribe function. */
  onChange(callback) {
    listeners.add(callback);
    return () => listeners.delete(callback);
  },
};
