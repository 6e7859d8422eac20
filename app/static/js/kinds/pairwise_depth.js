/* pairwise_depth: which of two body parts (green, pink) is closer to the camera. Keys 1 / 2. */
(function () {
  "use strict";
  var C = window.Crowdset;

  // A front-facing reference figure (the person's left is on the viewer's right), 100 x 172 box.
  var FIGURE = {
    head_top: [50, 6], head: [50, 16], nose: [50, 18], left_eye: [54, 14], right_eye: [46, 14],
    left_ear: [58, 16], right_ear: [42, 16], neck: [50, 32], thorax: [50, 36],
    right_shoulder: [34, 38], left_shoulder: [66, 38], right_elbow: [26, 62], left_elbow: [74, 62],
    right_wrist: [21, 86], left_wrist: [79, 86], pelvis: [50, 88], right_hip: [40, 90], left_hip: [60, 90],
    right_knee: [38, 124], left_knee: [62, 124], right_ankle: [37, 158], left_ankle: [63, 158],
  };
  var BONES = [
    ["head_top", "neck"], ["neck", "right_shoulder"], ["neck", "left_shoulder"],
    ["right_shoulder", "right_elbow"], ["right_elbow", "right_wrist"], ["left_shoulder", "left_elbow"],
    ["left_elbow", "left_wrist"], ["right_shoulder", "right_hip"], ["left_shoulder", "left_hip"],
    ["right_hip", "left_hip"], ["right_hip", "right_knee"], ["right_knee", "right_ankle"],
    ["left_hip", "left_knee"], ["left_knee", "left_ankle"],
  ];
  var ALIASES = { top_head: "head_top", headtop: "head_top", upper_neck: "neck", spine: "thorax", mid_hip: "pelvis" };

  function canonical(name) {
    var n = String(name || "").trim().toLowerCase().replace(/[\s\-.]+/g, "_");
    n = n.replace(/^l_/, "left_").replace(/^r_/, "right_");
    return ALIASES[n] || n;
  }
  function pretty(name) {
    var s = String(name || "").replace(/_/g, " ").trim();
    return s ? s.charAt(0).toUpperCase() + s.slice(1) : s;
  }

  var els = {};
  var payload = null;

  function drawSkeleton() {
    var node = els.skeleton;
    C.clear(node);
    var a = canonical(payload.keypoint_names[payload.pair[0]]);
    var b = canonical(payload.keypoint_names[payload.pair[1]]);
    if (FIGURE[a] && FIGURE[b]) {
      BONES.forEach(function (bone) {
        var p = FIGURE[bone[0]], q = FIGURE[bone[1]];
        C.svg("line", { x1: p[0], y1: p[1], x2: q[0], y2: q[1], "class": "bone" }, node);
      });
      C.svg("circle", { cx: 50, cy: 16, r: 9, "class": "joint" }, node);
      Object.keys(FIGURE).forEach(function (name) {
        if (/eye|ear|nose|^head$/.test(name)) return;
        var p = FIGURE[name];
        C.svg("circle", { cx: p[0], cy: p[1], r: 3, "class": "joint" }, node);
      });
      [[a, "first"], [b, "second"]].forEach(function (pair) {
        var p = FIGURE[pair[0]];
        C.svg("circle", { cx: p[0], cy: p[1], r: 6, "class": "joint " + pair[1] }, node);
      });
      var r = C.svg("text", { x: 4, y: 170, "class": "label" }, node); r.textContent = "right";
      var l = C.svg("text", { x: 96, y: 170, "class": "label", "text-anchor": "end" }, node); l.textContent = "left";
      return;
    }
    // Unknown joint names: draw this person's own keypoints, scaled into the box.
    var xs = payload.keypoints.map(function (k) { return k[0]; });
    var ys = payload.keypoints.map(function (k) { return k[1]; });
    var x0 = Math.min.apply(null, xs), x1 = Math.max.apply(null, xs);
    var y0 = Math.min.apply(null, ys), y1 = Math.max.apply(null, ys);
    var s = Math.min(88 / Math.max(1, x1 - x0), 160 / Math.max(1, y1 - y0));
    payload.keypoints.forEach(function (k, i) {
      var cls = i === payload.pair[0] ? "joint first" : i === payload.pair[1] ? "joint second" : "joint";
      C.svg("circle", { cx: 6 + (k[0] - x0) * s, cy: 6 + (k[1] - y0) * s, r: cls === "joint" ? 3 : 6, "class": cls }, node);
    });
  }

  C.registerKind("pairwise_depth", {
    setup: function (ctx) {
      els.scene = document.getElementById("scene");
      els.skeleton = document.getElementById("skeleton");
      els.buttons = [document.getElementById("choice-0"), document.getElementById("choice-1")];
      els.names = [document.getElementById("name-0"), document.getElementById("name-1")];
      els.buttons.forEach(function (button, i) {
        button.addEventListener("click", function () { ctx.commit({ closer: i }); });
      });
    },
    load: function (p) {
      payload = p;
      var sc = C.scene(els.scene, p.image);
      var r = Math.max(6, Math.round(Math.max(sc.width, sc.height) * 0.022));
      [0, 1].forEach(function (i) {
        var kp = p.keypoints[p.pair[i]];
        var cls = i === 0 ? "first" : "second";
        C.svg("circle", { cx: kp[0], cy: kp[1], r: r + 2, "class": "halo" }, els.scene);
        C.svg("circle", { cx: kp[0], cy: kp[1], r: r, "class": "kp-ring " + cls, "data-part": i }, els.scene);
        C.svg("circle", { cx: kp[0], cy: kp[1], r: Math.max(1.5, r / 5), "class": "kp-dot " + cls }, els.scene);
        var name = pretty(p.keypoint_names[p.pair[i]]);
        els.names[i].textContent = name;
      });
      els.scene.setAttribute("aria-label", "Photo; green circle: " + els.names[0].textContent + ", pink circle: " + els.names[1].textContent);
      drawSkeleton();
      return { closer: null };
    },
    render: function (state) {
      els.buttons.forEach(function (button, i) { button.setAttribute("aria-pressed", String(state.closer === i)); });
    },
    answer: function (state) { return state.closer === 0 || state.closer === 1 ? { closer: state.closer } : null; },
    describe: function (answer) {
      var name = document.getElementById("name-" + answer.closer);
      return (answer.closer === 0 ? "green" : "pink") + " (" + (name ? name.textContent : "") + ") is closer";
    },
    hint: function () { return "Choose the closer part: click a button or press 1 or 2."; },
    onKey: function (e, ctx) {
      if (e.ctrlKey || e.metaKey || e.altKey) return false;
      if (e.key === "1" || e.key === "2") { ctx.commit({ closer: e.key === "1" ? 0 : 1 }); return true; }
      return false;
    },
  });
})();
