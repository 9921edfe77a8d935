// uPlot, vendored under frontend/vendor/uplot (tools/vendor.sh), loaded once on first use.
// The file is an IIFE that defines the global `uPlot`; the page adds its <script> and
// stylesheet itself, so nothing is fetched before a chart is shown and nothing from a CDN.

const VENDOR = new URL("../../vendor/uplot/", import.meta.url);
let loading = null;

function addStylesheet(href) {
  const link = document.createElement("link");
  link.rel = "stylesheet";
  link.href = href;
  document.head.append(link);
}

/**
 * Resolve to the uPlot constructor, loading the vendored script on the first call.
 * @returns {Promise<Function>}
 */
export function loadUPlot() {
  if (window.uPlot) return Promise.resolve(window.uPlot);
  if (loading) return loading;
  addStylesheet(new URL("uPlot.min.css", VENDOR).href);
  loading = new Promise((resolve, reject) => {
    const script = document.createElement("script");
    script.src = new URL("uPlot.iife.min.js", VENDOR).href;
    script.onload = () => resolve(window.uPlot);
    script.onerror = () => {
      loading = null;
      script.remove();
      reject(new Error("the chart library (frontend/vendor/uplot) could not be loaded"));
    };
    document.head.append(script);
  });
  return loading;
}
