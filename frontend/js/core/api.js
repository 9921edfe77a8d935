// The REST API: JSON in and out with the session cookie; failures throw ApiError
// whose .message is the backend's own explanation (pages show it to the user).

/** A refused or failed request: `.status` (0 when the server cannot be reached), `.message`, `.detail`. */
export class ApiError extends Error {
  constructor(status, message, detail = null) {
    super(message);
    this.name = "ApiError";
    this.status = status;
    this.detail = detail;
  }
}

import { appPath } from "./base.js";

const unauthorizedListeners = new Set();

/** The message of a backend error body: `detail` as text, or its validation problems joined. */
export function errorMessage(body, status) {
  const detail = body && typeof body === "object" ? body.detail : body;
  if (typeof detail === "string" && detail) return detail;
  if (Array.isArray(detail) && detail.length) {
    return detail.map((problem) => {
      const where = Array.isArray(problem.loc) ? problem.loc.filter((p) => p !== "body").join(".") : "";
      return where ? `${where}: ${problem.msg}` : String(problem.msg ?? problem);
    }).join("; ");
  }
  return `the server answered ${status}`;
}

async function request(method, path, body) {
  const init = { method, credentials: "same-origin", headers: { Accept: "application/json" } };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(appPath(path), init);
  } catch {
    throw new ApiError(0, "the server cannot be reached");
  }
  const text = await response.text();
  let data = null;
  if (text) {
    try { data = JSON.parse(text); } catch { data = text; }
  }
  if (!response.ok) {
    if (response.status === 401 && path !== "/api/auth/login") unauthorizedListeners.forEach((cb) => cb());
    throw new ApiError(response.status, errorMessage(data, response.status), data);
  }
  return data;
}

export const api = {
  get: (path) => request("GET", path),
  post: (path, body) => request("POST", path, body),
  put: (path, body) => request("PUT", path, body),
  patch: (path, body) => request("PATCH", path, body),
  del: (path) => request("DELETE", path),
  /** Fetch `path` and save it as `filename` (a CSV, a JSON export). */
  async download(path, filename) {
    let response;
    try {
      response = await fetch(appPath(path), { credentials: "same-origin" });
    } catch {
      throw new ApiError(0, "the server cannot be reached");
    }
    if (!response.ok) {
      const text = await response.text();
      let data = text;
      try { data = JSON.parse(text); } catch { /* not JSON: the text itself */ }
      throw new ApiError(response.status, errorMessage(data, response.status), data);
    }
    const url = URL.createObjectURL(await response.blob());
    const link = document.createElement("a");
    link.href = url;
    link.download = filename;
    document.body.append(link);
    link.click();
    link.remove();
    setTimeout(() => URL.revokeObjectURL(url), 1000);
  },
  /** `callback()` whenever a request answers 401 (the session ended); returns an unsubscribe function. */
  onUnauthorized(callback) {
    unauthorizedListeners.add(callback);
    return () => unauthorizedListeners.delete(callback);
  },
};
