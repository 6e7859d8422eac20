/*
 * orientation: a dial for the torso's pan angle. Convention (tasks.md): viewed from above with the
 * camera at the bottom, 0 = facing the camera, 90 = facing the image's right, 180 = away,
 * 270 = the image's left, counter-clockwise on screen. A facing direction on screen is
 * (sin a, cos a) with y pointing down, so the figure drawn facing down is rotated by -a.
 */
(function () {
  "use strict";
  var C = window.Crowdset;
  var els = {};
  var QUICK = { f: 0, r: 90, b: 180, l: 270 };
  var WORDS = [
    "facing the camera", "facing the camera, turned to the image's right", "facing the image's right",
    "facing away, turned to the image's right", "facing away from the camera", "facing away, turned to the image's left",
    "facing the image's left", "facing the camera, turned to the image's left",
  ];

  function wrap(a) { a = Math.round(a) % 360; return a < 0 ? a + 360 : a; }
  function fromPointer(e) {
    var rect = els.dial.getBoundingClientRect();
    var dx = e.clientX - (rect.left + rect.width / 2);
    var dy = e.clientY - (rect.top + rect.height / 2);
    if (dx === 0 && dy === 0) return null;
    return wrap(Math.atan2(dx, dy) * 180 / Math.PI);
  }

  C.registerKind("orientation", {
    setup: function (ctx) {
      els.scene = document.getElementById("scene");
      els.dial = document.getElementById("dial");
      els.figure = document.getElementById("dial-figure");
      els.readout = document.getElementById("angle-readout");
      els.words = document.getElementById("angle-words");
      var ticks = document.getElementById("dial-ticks");
      for (var a = 0; a < 360; a += 15) {
        var rad = a * Math.PI / 180, major = a % 90 === 0;
        var r0 = major ? 84 : 92;
        C.svg("line", { x1: r0 * Math.sin(rad), y1: r0 * Math.cos(rad), x2: 100 * Math.sin(rad), y2: 100 * Math.cos(rad),
          "class": major ? "tick major" : "tick" }, ticks);
      }
      var dragging = false;
      els.dial.addEventListener("pointerdown", function (e) {
        var a = fromPointer(e);
        if (a === null) return;
        e.preventDefault();
        dragging = true;
        els.dial.focus();
        try { els.dial.setPointerCapture(e.pointerId); } catch (err) { /* synthetic pointers */ }
        ctx.begin();
        ctx.replace({ angle: a });
      });
      els.dial.addEventListener("pointermove", function (e) {
        if (!dragging) return;
        var a = fromPointer(e);
        if (a !== null) ctx.replace({ angle: a });
      });
      var stop = function () { if (dragging) { dragging = false; ctx.end(); } };
      els.dial.addEventListener("pointerup", stop);
      els.dial.addEventListener("pointercancel", stop);
      Array.prototype.forEach.call(document.querySelectorAll(".quick-angles button"), function (b) {
        b.addEventListener("click", function () { ctx.commit({ angle: parseInt(b.getAttribute("data-angle"), 10) }); });
      });
    },
    load: function (p) {
      var sc = C.scene(els.scene, p.image);
      if (Array.isArray(p.bbox) && p.bbox.length === 4) {
        var b = p.bbox;
        C.svg("rect", { x: b[0], y: b[1], width: b[2], height: b[3], "class": "crop-frame" }, els.scene);
        // Zoom to the person with some context around them.
        var mx = b[2] * 0.35, my = b[3] * 0.2;
        var x0 = Math.max(0, b[0] - mx), y0 = Math.max(0, b[1] - my);
        var x1 = Math.min(sc.width, b[0] + b[2] + mx), y1 = Math.min(sc.height, b[1] + b[3] + my);
        if (x1 - x0 > 8 && y1 - y0 > 8) els.scene.setAttribute("viewBox", [x0, y0, x1 - x0, y1 - y0].join(" "));
      }
      return { angle: null };
    },
    render: function (state) {
      var set = state.angle !== null;
      els.dial.classList.toggle("unset", !set);
      els.figure.setAttribute("transform", "rotate(" + (set ? -state.angle : 0) + ")");
      els.readout.textContent = set ? state.angle + "°" : "–";
      els.words.textContent = set ? WORDS[Math.round(state.angle / 45) % 8] : "Drag the dial, or use the arrow keys.";
      els.dial.setAttribute("aria-valuenow", set ? String(state.angle) : "");
      els.dial.setAttribute("aria-valuetext", set ? state.angle + " degrees, " + WORDS[Math.round(state.angle / 45) % 8] : "not set");
    },
    answer: function (state) { return state.angle === null ? null : { angle_deg: state.angle }; },
    describe: function (answer) { return "the torso faces " + Math.round(answer.angle_deg) + "° on the dial"; },
    hint: function () { return "Set the dial to the direction the torso faces."; },
    onKey: function (e, ctx) {
      if (e.ctrlKey || e.metaKey || e.altKey) return false;
      var step = e.shiftKey ? 1 : 5;
      var current = ctx.state.angle === null ? 0 : ctx.state.angle;
      var delta = { ArrowRight: step, ArrowUp: step, ArrowLeft: -step, ArrowDown: -step, PageUp: 45, PageDown: -45 }[e.key];
      if (delta !== undefined) {
        ctx.commit({ angle: ctx.state.angle === null ? 0 : wrap(current + delta) });
        return true;
      }
      var quick = QUICK[String(e.key).toLowerCase()];
      if (quick !== undefined) { ctx.commit({ angle: quick }); return true; }
      return false;
    },
  });
})();
