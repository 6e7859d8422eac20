/* Console behaviour that needs no server round trip: confirmations, auto-submitting filters and a
   refresh while background work (an export) is still running. No inline scripts (CSP). */
(function () {
  "use strict";
  document.addEventListener("click", function (event) {
    var button = event.target.closest("[data-confirm]");
    if (button && !window.confirm(button.getAttribute("data-confirm"))) event.preventDefault();
  });
  document.addEventListener("change", function (event) {
    if (event.target.matches("select[data-autosubmit]")) event.target.form.submit();
  });
  if (document.querySelector("[data-reload-while]")) {
    window.setTimeout(function () { window.location.reload(); }, 1500);
  }
})();
