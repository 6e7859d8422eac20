/* portrait_reorder: sort thumbnails nearest first by pointer drag (mouse, touch) or keyboard. */
(function () {
  "use strict";
  var C = window.Crowdset;
  var els = {};
  var urls = {};
  var focusId = null;
  var drag = null;

  function moveTo(order, id, index) {
    var out = order.filter(function (x) { return x !== id; });
    index = Math.max(0, Math.min(out.length, index));
    out.splice(index, 0, id);
    return out;
  }
  function thumbs() { return Array.prototype.slice.call(els.strip.querySelectorAll(".thumb")); }
  function thumbOf(id) { return thumbs().filter(function (t) { return t.getAttribute("data-id") === id; })[0]; }

  function commitMove(ctx, id, index) {
    var order = moveTo(ctx.state.order, id, index);
    if (order.join("\u0000") === ctx.state.order.join("\u0000")) return;
    ctx.commit({ order: order, moves: ctx.state.moves + 1 });
  }
  function setFocus(id, takeFocus) {
    focusId = id;
    thumbs().forEach(function (t) { t.classList.toggle("focused", t.getAttribute("data-id") === id); });
    var t = thumbOf(id);
    if (t && takeFocus) t.focus();
    showPreview(id);
  }
  function showPreview(id) {
    if (!id || !urls[id]) return;
    if (els.preview.getAttribute("src") !== urls[id]) els.preview.setAttribute("src", urls[id]);
    var t = thumbOf(id);
    var pos = t ? thumbs().indexOf(t) + 1 : 0;
    els.caption.textContent = "Photo in position " + pos + " of " + thumbs().length;
  }

  /* Where a drop at (x, y) lands: the index of the thumbnail under the point, before or after it. */
  function dropIndex(x, y, draggedId) {
    var list = thumbs().filter(function (t) { return t.getAttribute("data-id") !== draggedId; });
    var best = { index: list.length, dist: Infinity, after: true, node: null };
    list.forEach(function (t, i) {
      var r = t.getBoundingClientRect();
      var cx = r.left + r.width / 2, cy = r.top + r.height / 2;
      var d = Math.pow(Math.max(0, Math.abs(x - cx) - r.width / 2), 2) + Math.pow(Math.max(0, Math.abs(y - cy) - r.height / 2), 2) * 4;
      if (d < best.dist || (d === best.dist && Math.abs(x - cx) < best.dx)) {
        best = { index: x < cx ? i : i + 1, dist: d, after: x >= cx, node: t, dx: Math.abs(x - cx) };
      }
    });
    return best;
  }
  function clearIndicators() {
    thumbs().forEach(function (t) { t.classList.remove("drop-before", "drop-after", "dragging"); });
  }

  C.registerKind("portrait_reorder", {
    setup: function (ctx) {
      els.strip = document.getElementById("strip");
      els.preview = document.getElementById("preview-image");
      els.caption = document.getElementById("preview-caption");
      els.summary = document.getElementById("moves-summary");
      this.ctx = ctx;
      window.addEventListener("pointermove", function (e) {
        if (!drag) return;
        var dist = Math.abs(e.clientX - drag.x) + Math.abs(e.clientY - drag.y);
        if (!drag.active && dist < 6) return;
        if (!drag.active) {
          drag.active = true;
          drag.ghost = drag.node.querySelector("img").cloneNode(false);
          drag.ghost.className = "drag-ghost";
          document.body.appendChild(drag.ghost);
          drag.node.classList.add("dragging");
        }
        drag.ghost.style.left = (e.clientX - 45) + "px";
        drag.ghost.style.top = (e.clientY - 60) + "px";
        var target = dropIndex(e.clientX, e.clientY, drag.id);
        thumbs().forEach(function (t) { t.classList.remove("drop-before", "drop-after"); });
        if (target.node) target.node.classList.add(target.after ? "drop-after" : "drop-before");
      });
      var finish = function (e, cancelled) {
        if (!drag) return;
        var d = drag;
        drag = null;
        if (d.ghost) d.ghost.remove();
        clearIndicators();
        if (d.active && !cancelled) commitMove(ctx, d.id, dropIndex(e.clientX, e.clientY, d.id).index);
        setFocus(d.id, true);
      };
      window.addEventListener("pointerup", function (e) { finish(e, false); });
      window.addEventListener("pointercancel", function (e) { finish(e, true); });
    },
    load: function (p) {
      var ctx = this.ctx;
      urls = {};
      C.clear(els.strip);
      (p.portraits || []).forEach(function (portrait) {
        var id = String(portrait.portrait_id);
        urls[id] = C.mediaUrl(portrait.url);
        var li = document.createElement("li");
        li.className = "thumb";
        li.tabIndex = 0;
        li.setAttribute("data-id", id);
        li.setAttribute("aria-roledescription", "sortable photo");
        var img = document.createElement("img");
        img.alt = "";
        img.draggable = false;
        if (urls[id]) img.src = urls[id];
        var pos = document.createElement("span");
        pos.className = "pos";
        li.appendChild(img);
        li.appendChild(pos);
        li.addEventListener("pointerdown", function (e) {
          if (e.button !== undefined && e.button !== 0) return;
          e.preventDefault();
          drag = { id: id, node: li, x: e.clientX, y: e.clientY, active: false, ghost: null };
        });
        li.addEventListener("pointerenter", function () { if (!drag) showPreview(id); });
        li.addEventListener("pointerleave", function () { if (!drag && focusId) showPreview(focusId); });
        li.addEventListener("focus", function () { if (focusId !== id) setFocus(id, false); });
        els.strip.appendChild(li);
      });
      var ids = (p.portraits || []).map(function (x) { return String(x.portrait_id); });
      focusId = ids[0] || null;
      return { order: ids, moves: 0 };
    },
    render: function (state) {
      var nodes = {};
      thumbs().forEach(function (t) { nodes[t.getAttribute("data-id")] = t; });
      var hadFocus = document.activeElement && document.activeElement.classList && document.activeElement.classList.contains("thumb");
      state.order.forEach(function (id, i) {
        var node = nodes[id];
        els.strip.appendChild(node); // re-appending in order moves the node
        node.querySelector(".pos").textContent = String(i + 1);
        node.setAttribute("aria-label", "Photo " + (i + 1) + " of " + state.order.length);
      });
      if (hadFocus && focusId && nodes[focusId]) nodes[focusId].focus();
      setFocus(focusId, false);
      els.summary.textContent = state.moves
        ? state.moves + (state.moves === 1 ? " move so far." : " moves so far.")
        : "Move at least one photo to submit.";
    },
    answer: function (state) { return state.moves > 0 ? { order: state.order.slice() } : null; },
    hint: function () { return "Drag the photos into order, nearest first."; },
    onKey: function (e, ctx) {
      if (e.ctrlKey || e.metaKey || e.altKey || !focusId) return false;
      var order = ctx.state.order;
      var index = order.indexOf(focusId);
      if (e.key === "ArrowLeft" || e.key === "ArrowRight" || e.key === "ArrowUp" || e.key === "ArrowDown") {
        var forward = e.key === "ArrowRight" || e.key === "ArrowDown";
        if (e.shiftKey) commitMove(ctx, focusId, index + (forward ? 1 : -1));
        else setFocus(order[Math.max(0, Math.min(order.length - 1, index + (forward ? 1 : -1)))], true);
        var t = thumbOf(focusId);
        if (t) t.focus();
        return true;
      }
      if (/^[1-9]$/.test(e.key)) {
        var target = parseInt(e.key, 10) - 1;
        if (target < order.length) commitMove(ctx, focusId, target);
        return true;
      }
      if (e.key === "Home" || e.key === "End") {
        if (e.shiftKey) commitMove(ctx, focusId, e.key === "Home" ? 0 : order.length - 1);
        else setFocus(order[e.key === "Home" ? 0 : order.length - 1], true);
        return true;
      }
      return false;
    },
  });
})();
