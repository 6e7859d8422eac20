/* keypoints: click each body part of one person in order; visible / occluded / not in the image.
   Keys: V visible, O occluded, N not in the image, [ ] previous / next part. Drag a point to move it. */
(function () {
  "use strict";
  var C = window.Crowdset;

  var COCO_NAMES = ["nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee",
    "left_ankle", "right_ankle"];
  var COCO_SKELETON = [[16, 14], [14, 12], [17, 15], [15, 13], [12, 13], [6, 12], [7, 13], [6, 7], [6, 8], [7, 9],
    [8, 10], [9, 11], [2, 3], [1, 2], [1, 3], [2, 4], [3, 5], [4, 6], [5, 7]];
  // COCO's colours: the person's left red, right green, the middle (nose) blue.
  var COLOURS = { left: "#ff3b3b", right: "#22c55e", middle: "#2f7bff" };

  var els = {};
  var payload = null, names = [], limbs = [], size = { width: 1, height: 1 }, radius = 6;
  var drag = null;

  function side(name) { return /^left/.test(name) ? "left" : /^right/.test(name) ? "right" : "middle"; }
  /* A limb is the colour of its side; nose-to-eye limbs take the eye's side, a left-right limb is the middle's. */
  function limbSide(a, b) {
    if (a === b) return a;
    if (a === "middle") return b;
    if (b === "middle") return a;
    return "middle";
  }
  function pretty(name) {
    var s = String(name || "").replace(/_/g, " ").trim();
    return s ? s.charAt(0).toUpperCase() + s.slice(1) : s;
  }
  function clamp(v, lo, hi) { return Math.max(lo, Math.min(hi, v)); }

  function toImage(e) {
    var pt = els.scene.createSVGPoint();
    pt.x = e.clientX; pt.y = e.clientY;
    var m = els.scene.getScreenCTM();
    if (!m) return null;
    var p = pt.matrixTransform(m.inverse());
    return [Math.round(clamp(p.x, 0, size.width) * 10) / 10, Math.round(clamp(p.y, 0, size.height) * 10) / 10];
  }

  function nextOpen(points, from) {
    for (var i = 0; i < points.length; i++) {
      var j = (from + i) % points.length;
      if (points[j] === null) return j;
    }
    return -1;
  }

  function place(ctx, xy) {
    var s = C.clone(ctx.state);
    if (s.current < 0) return;
    s.points[s.current] = [xy[0], xy[1], s.mode];
    s.current = nextOpen(s.points, s.current + 1);
    ctx.commit(s);
  }

  function skip(ctx) {
    var s = C.clone(ctx.state);
    if (s.current < 0) return;
    s.points[s.current] = [0, 0, 0];
    s.current = nextOpen(s.points, s.current + 1);
    ctx.commit(s);
  }

  function select(ctx, index) {
    var s = C.clone(ctx.state);
    s.current = (index + s.points.length) % s.points.length;
    s.points[s.current] = null; // redo this part
    ctx.commit(s);
  }

  function setMode(ctx, mode) {
    var s = C.clone(ctx.state);
    s.mode = mode;
    ctx.commit(s);
  }

  function drawOverlay(state) {
    C.clear(els.overlay);
    var pts = state.points;
    limbs.forEach(function (limb) {
      var a = pts[limb[0] - 1], b = pts[limb[1] - 1];
      if (!a || !b || a[2] === 0 || b[2] === 0) return;
      var sa = side(names[limb[0] - 1]), sb = side(names[limb[1] - 1]);
      var colour = COLOURS[limbSide(sa, sb)];
      var attrs = { x1: a[0], y1: a[1], x2: b[0], y2: b[1], stroke: colour, "stroke-width": 3, "class": "limb",
        "vector-effect": "non-scaling-stroke", "stroke-linecap": "round", "pointer-events": "none" };
      if (a[2] === 1 || b[2] === 1) attrs["stroke-dasharray"] = "6 4";
      C.svg("line", attrs, els.overlay);
    });
    pts.forEach(function (p, i) {
      if (!p || p[2] === 0) return;
      var colour = COLOURS[side(names[i])];
      var g = C.svg("g", { "class": "kp", "data-part": i }, els.overlay);
      C.svg("circle", { cx: p[0], cy: p[1], r: radius + 2, fill: "none", stroke: "rgba(0,0,0,.6)", "stroke-width": 4,
        "vector-effect": "non-scaling-stroke", "pointer-events": "none" }, g);
      var attrs = { cx: p[0], cy: p[1], r: radius, "class": "kp-handle", "data-part": i, "vector-effect": "non-scaling-stroke",
        stroke: colour, "stroke-width": 3, fill: p[2] === 2 ? colour : "rgba(255,255,255,.15)" };
      if (p[2] === 1) attrs["stroke-dasharray"] = "3 2";
      var c = C.svg("circle", attrs, g);
      c.setAttribute("cursor", "move");
      var t = C.svg("title", {}, c); t.textContent = pretty(names[i]) + (p[2] === 1 ? " (occluded)" : "");
    });
  }

  function drawList(state) {
    C.clear(els.list);
    var done = 0;
    state.points.forEach(function (p, i) {
      var li = document.createElement("li");
      li.id = "part-" + i;
      li.className = "part " + side(names[i]) + (i === state.current ? " current" : "") + (p ? " done" : "");
      var status = !p ? (i === state.current ? "← now" : "") : p[2] === 2 ? "visible" : p[2] === 1 ? "occluded" : "not in image";
      var button = document.createElement("button");
      button.type = "button";
      button.className = "part-button";
      button.setAttribute("data-part", i);
      button.setAttribute("aria-current", i === state.current ? "step" : "false");
      button.textContent = pretty(names[i]) + (status ? " — " + status : "");
      li.appendChild(button);
      els.list.appendChild(li);
      if (p) done += 1;
    });
    els.done.textContent = String(done);
    els.total.textContent = String(state.points.length);
  }

  C.registerKind("keypoints", {
    setup: function (ctx) {
      els.scene = document.getElementById("scene");
      els.list = document.getElementById("part-list");
      els.current = document.getElementById("current-part");
      els.prompt = document.getElementById("prompt");
      els.done = document.getElementById("parts-done");
      els.total = document.getElementById("parts-total");
      els.modeVisible = document.getElementById("mode-visible");
      els.modeOccluded = document.getElementById("mode-occluded");
      els.modeVisible.addEventListener("click", function () { setMode(ctx, 2); });
      els.modeOccluded.addEventListener("click", function () { setMode(ctx, 1); });
      document.getElementById("skip-part").addEventListener("click", function () { skip(ctx); });
      els.list.addEventListener("click", function (e) {
        var b = e.target.closest ? e.target.closest("[data-part]") : null;
        if (b) select(ctx, parseInt(b.getAttribute("data-part"), 10));
      });
      els.scene.addEventListener("pointerdown", function (e) {
        if (e.button !== undefined && e.button !== 0) return;
        var target = e.target;
        var xy = toImage(e);
        if (!xy) return;
        if (target && target.classList && target.classList.contains("kp-handle")) {
          drag = { part: parseInt(target.getAttribute("data-part"), 10), moved: false };
          try { els.scene.setPointerCapture(e.pointerId); } catch (err) { /* synthetic pointers */ }
          ctx.begin();
          e.preventDefault();
          return;
        }
        place(ctx, xy);
        e.preventDefault();
      });
      els.scene.addEventListener("pointermove", function (e) {
        if (!drag) return;
        var xy = toImage(e);
        if (!xy) return;
        var s = C.clone(ctx.state);
        var p = s.points[drag.part];
        if (!p) return;
        s.points[drag.part] = [xy[0], xy[1], p[2]];
        drag.moved = true;
        ctx.replace(s);
      });
      var stop = function () { if (drag) { drag = null; ctx.end(); } };
      els.scene.addEventListener("pointerup", stop);
      els.scene.addEventListener("pointercancel", stop);
    },
    load: function (p) {
      payload = p;
      names = Array.isArray(p.keypoint_names) && p.keypoint_names.length ? p.keypoint_names : COCO_NAMES;
      limbs = Array.isArray(p.skeleton) ? p.skeleton : COCO_SKELETON;
      var sc = C.scene(els.scene, p.image);
      size = { width: sc.width, height: sc.height };
      var person = { bbox: p.bbox, segmentation: p.segmentation };
      var region = C.region(els.scene, person, "outline person");
      Array.prototype.forEach.call(region.childNodes, function (n) {
        n.setAttribute("fill", "rgba(47,123,255,.12)"); n.setAttribute("stroke", "#2f7bff");
        n.setAttribute("stroke-width", "2"); n.setAttribute("vector-effect", "non-scaling-stroke");
        n.setAttribute("pointer-events", "none");
      });
      var b = p.bbox;
      radius = Math.max(3, Math.round(Math.max(sc.width, sc.height) * 0.008));
      els.overlay = C.svg("g", { "class": "keypoints-overlay" }, els.scene);
      els.scene.setAttribute("aria-label", "Photo; the person to annotate is outlined in blue, box at " +
        Math.round(b[0]) + ", " + Math.round(b[1]));
      var points = names.map(function () { return null; });
      return { points: points, current: 0, mode: 2 };
    },
    render: function (state) {
      drawOverlay(state);
      drawList(state);
      var cur = state.current;
      els.current.textContent = cur >= 0 ? pretty(names[cur]) : "—";
      els.prompt.firstChild.textContent = cur >= 0 ? (state.mode === 1 ? "Occluded: click your best guess of the " : "Click the ") : "All parts done. ";
      if (cur < 0) els.current.textContent = "Submit, or drag points to correct";
      els.modeVisible.setAttribute("aria-pressed", String(state.mode === 2));
      els.modeOccluded.setAttribute("aria-pressed", String(state.mode === 1));
      els.scene.setAttribute("data-current", String(cur));
    },
    answer: function (state) {
      if (state.points.some(function (p) { return p === null; })) return null;
      return { keypoints: state.points.map(function (p) { return p[2] === 0 ? [0, 0, 0] : [p[0], p[1], p[2]]; }) };
    },
    confirm: function (state) {
      if (!state.points.every(function (p) { return p && p[2] === 0; })) return null;
      return "Every part is marked \u201cnot in the image\u201d: this person gets no keypoints at all. Send it like that?";
    },
    hint: function (state) {
      var left = state.points.filter(function (p) { return p === null; }).length;
      return left + " part" + (left === 1 ? "" : "s") + " left: click each, or press N when it is outside the photo.";
    },
    onKey: function (e, ctx) {
      if (e.ctrlKey || e.metaKey || e.altKey) return false;
      var k = e.key;
      if (k === "v" || k === "V") { setMode(ctx, 2); return true; }
      if (k === "o" || k === "O") { setMode(ctx, 1); return true; }
      if (k === "n" || k === "N" || k === "s" || k === "S") { skip(ctx); return true; }
      if (k === "[" || k === "]") {
        var cur = ctx.state.current < 0 ? (k === "[" ? 0 : -1) : ctx.state.current;
        select(ctx, cur + (k === "]" ? 1 : -1));
        return true;
      }
      return false;
    },
  });
})();
