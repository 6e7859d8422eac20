/* The completion page forwards to the study's completion URL after a short pause. */
(function () {
  "use strict";
  function go() {
    var link = document.getElementById("completion-link");
    if (!link) return;
    var seconds = parseFloat(link.getAttribute("data-auto-redirect") || "0");
    if (!(seconds >= 0)) return;
    window.setTimeout(function () { window.location.assign(link.href); }, seconds * 1000);
  }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", go);
  else go();
})();
