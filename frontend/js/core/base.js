// Where the app lives: "/" served directly, or a reverse proxy's sub-path such as "/lbcb/"
// (lbcb-om serve --root-path). Every REST path, websocket and the 3D view's frame is taken
// relative to it, so the same files work under any prefix. The root is two folders above
// this module (js/core/base.js).

const ROOT_PATH = new URL("../../", import.meta.url).pathname;

/** `path` ("/api/...") under the app's root path. */
export function appPath(path) {
  return ROOT_PATH + path.replace(/^\/+/, "");
}

/** The websocket URL of `path` ("/ws/...") under the app's root, wss: on an https: page. */
export function socketUrl(path) {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}${appPath(path)}`;
}
