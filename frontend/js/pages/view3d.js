// The 3D view: viser's client in an <iframe src="/viser/"> (served and proxied by the backend
// behind the login). The frame exists only while the page is mounted and the tab is visible:
// Chromium's software WebGL starves every other page on a small machine, and with no frame open
// the backend stops moving the scene. Colour (stroke or force usage) and the specimen's
// exaggeration are controls in viser's own panel, inside the frame; they are each viewer's own
// display settings (nobody else's view changes) and command nothing.

import { appPath } from "../core/base.js";
import { h } from "../core/dom.js";

const SCENE_URL = appPath("/viser/");
const MIN_HEIGHT_PX = 360;
const BOTTOM_MARGIN_PX = 16;

export function mount(root, ctx) {
  const holder = h("div", { class: "view3d-holder", style: { position: "relative" } });
  const note = h("p", { class: "view3d-note", style: { color: "var(--muted)", margin: "0 0 8px" } },
    "Platform at its measured pose, the blue ghost at the target, the control point's axes; actuators ",
    "coloured by stroke or force usage (green, amber at 50 %, red from 90 %); the specimen drawn with ",
    "its lateral deformation exaggerated. Colour and exaggeration are set in the view's own panel.");
  const pause = h("button", { type: "button", id: "view3d-pause", onclick: () => toggle() }, "Pause");
  root.append(
    h("div", { class: "view3d-head", style: { display: "flex", gap: "12px", alignItems: "baseline", flexWrap: "wrap" } },
      h("h2", { style: { margin: "0 0 6px", fontSize: "var(--font-size-large)" } }, "3D view"), pause),
    note, holder);

  let frame = null;
  let paused = false;

  function fit() {
    if (!frame) return;
    const top = frame.getBoundingClientRect().top + window.scrollY;
    frame.style.height = `${Math.max(MIN_HEIGHT_PX, window.innerHeight - top - BOTTOM_MARGIN_PX)}px`;
  }

  function open() {
    if (frame || paused || document.hidden) return;
    frame = h("iframe", {
      src: SCENE_URL, id: "view3d-frame", title: "3D view of the box, its actuators and the specimen",
      style: { display: "block", width: "100%", border: "1px solid var(--border)",
               borderRadius: "var(--radius)", background: "var(--panel)" },
    });
    holder.append(frame);
    fit();
  }

  function close() {
    if (!frame) return;
    frame.src = "about:blank";          // ends the websocket and the WebGL context at once
    frame.remove();
    frame = null;
  }

  function toggle() {
    paused = !paused;
    pause.textContent = paused ? "Resume" : "Pause";
    pause.setAttribute("aria-pressed", String(paused));
    if (paused) {
      close();
      holder.append(h("p", { class: "view3d-paused", style: { color: "var(--muted)" } },
        "The 3D view is paused."));
    } else {
      holder.querySelector(".view3d-paused")?.remove();
      open();
    }
  }

  const onVisibility = () => (document.hidden ? close() : open());
  document.addEventListener("visibilitychange", onVisibility);
  window.addEventListener("resize", fit);
  // The header and status bar above wrap when their contents change: fit the frame again then.
  const above = new ResizeObserver(fit);
  for (const el of [document.querySelector(".top"), note]) if (el) above.observe(el);
  pause.setAttribute("aria-pressed", "false");
  open();

  return {
    unmount() {
      document.removeEventListener("visibilitychange", onVisibility);
      window.removeEventListener("resize", fit);
      above.disconnect();
      close();
    },
  };
}
