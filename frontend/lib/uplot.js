// @ts-check
// Written by frontend/vendor/refresh.sh (make vendor): the one place that names the
// vendored uPlot files. Importing this also loads uPlot's stylesheet, once.
import uPlot from "../vendor/uPlot-1.6.32.esm.js";

const CSS_HREF = "/vendor/uPlot-1.6.32.min.css";
if (!document.querySelector(`link[href="${CSS_HREF}"]`)) {
  const link = document.createElement("link");
  link.rel = "stylesheet";
  link.href = CSS_HREF;
  document.head.append(link);
}
export default uPlot;
