// @ts-check
// Written by frontend/vendor/refresh.sh (make vendor): the one place that names the
// vendored Preact + hooks + htm module's versioned file. Import from here.
export * from "../vendor/preact-htm-3.1.1.module.js";
