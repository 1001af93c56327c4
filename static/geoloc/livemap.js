/* geoloc live map: keeps folium's feature groups in step with the side server's GeoJSON.
 *
 * Polls <api>/version every cfg.pollMs; when the version changes it fetches <api>/layers.geojson with the hash of
 * each layer it already has, and the server sends only the layers whose content changed, as a delta (the features
 * added or changed, the ids removed) when it still knows the content the page has. Only the features whose JSON
 * changed are replaced, so the map is never redrawn as a whole and the view (zoom,
 * pan) is never touched, except once per new `focus` the app sets (reviewer mode). Every text is shown with
 * textContent: nothing from the data is ever parsed as HTML.
 */
(function () {
  "use strict";

  function el(tag, cls, text) {
    var e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined && text !== null) e.textContent = String(text);
    return e;
  }

  function num(v, digits, unit) {
    if (v === null || v === undefined || v === "" || !isFinite(Number(v))) return null;
    return Number(v).toFixed(digits) + (unit || "");
  }

  function withClient(url, cfg) {
    return cfg.client ? url + (url.indexOf("?") < 0 ? "?" : "&") + "client=" + encodeURIComponent(cfg.client) : url;
  }

  // popup rows per layer: [property, label, formatter]
  var FIELDS = {
    estimates: [["kind", "kind"], ["sign_code", "sign code"], ["review_status", "review"], ["n_obs", "n_obs"],
      ["sigma_m", "sigma", function (v) { return num(v, 2, " m"); }],
      ["error_m", "error vs truth", function (v) { return num(v, 2, " m"); }],
      ["nvdb_offset_m", "NVDB offset", function (v) { return num(v, 2, " m"); }],
      ["height_above_road_m", "base", function (v, p) {
        if (p.method !== "3d" || !isFinite(v) || v === null) { return null; }
        return Math.abs(v) < 0.05 ? "at road level (3D)" : num(Math.abs(v), 2, " m") + (v < 0 ? " below" : " above") + " the road (3D)";
      }],
      ["note", "note"]],
    truth: [["kind", "kind"]],
    nvdb: [["sign_code", "sign code"], ["type_id", "type"],
      ["egengeometri", "egengeometri", function (v) { return v === false ? "false (position from the road network)" : (v === true ? "true" : null); }]],
    matches: [["sign_code", "sign code"], ["offset_m", "offset", function (v) { return num(v, 2, " m"); }],
      ["bearing_deg", "bearing", function (v) { return num(v, 0, " deg"); }],
      ["exceeds", "exceeds limit", function (v) { return v === true ? "yes" : (v === false ? "no" : null); }]],
    vehicle: [["camera", "camera"], ["frame", "frame"], ["heading_deg", "heading", function (v) { return num(v, 1, " deg"); }]]
  };

  function title(layer, p) {
    switch (layer) {
      case "estimates": return "Object " + p.object_id;
      case "truth": return "CPOS truth " + (p.object_id === null || p.object_id === undefined ? "" : p.object_id);
      case "nvdb": return "NVDB " + (p.nvdb_id === null || p.nvdb_id === undefined ? "" : p.nvdb_id);
      case "matches": return "NVDB " + p.nvdb_id + " -> object " + p.object_id;
      case "vehicle": return p.label || "Vehicle";
      default: return layer;
    }
  }

  function popupContent(layer, p) {
    var box = el("div", "geoloc-popup");
    box.appendChild(el("div", "geoloc-popup-title", title(layer, p)));
    var table = el("table");
    (FIELDS[layer] || []).forEach(function (f) {
      var v = p[f[0]];
      // texts the server formatted (the panel's own formatting: the same figures in both places)
      var text = (p.texts && p.texts[f[0]] !== undefined) ? p.texts[f[0]]
        : (f[2] ? f[2](v, p) : (v === null || v === undefined || v === "" ? null : v));
      if (text === null || text === undefined) return;
      var tr = el("tr");
      tr.appendChild(el("th", null, f[1]));
      tr.appendChild(el("td", null, text));
      table.appendChild(tr);
    });
    box.appendChild(table);
    return box;
  }

  // kept clear of the zoom buttons (top left) and inside a small panel iframe: Leaflet pans the map to show it
  var POPUP = {
    maxWidth: Math.max(160, Math.min(300, window.innerWidth - 90)), minWidth: 120,
    autoPan: true, autoPanPaddingTopLeft: [48, 12], autoPanPaddingBottomRight: [12, 12]
  };

  /* the layer holding a feature's popup (an estimate's dot inside its group) */
  function popupOf(lyr) {
    if (!lyr) return null;
    if (lyr.geolocDot) return lyr.geolocDot;
    return lyr.getPopup && lyr.getPopup() ? lyr : null;
  }

  /* A feature was redrawn (its data changed, e.g. selecting it on the first click): its open popup stays open. */
  function replaced(oldLyr, newLyr) {
    var a = popupOf(oldLyr);
    var open = !!(a && a.isPopupOpen && a.isPopupOpen());
    return function () { var b = popupOf(newLyr); if (open && b) b.openPopup(); };
  }

  function LiveMap(map, groups, cfg) {
    this.map = map;
    this.groups = groups;
    this.cfg = cfg;
    this.items = {};   // layer -> {key -> {json, layer}}
    this.known = {};   // layer -> content hash
    this.version = null;
    this.focusSeq = null;
    this.fitted = !cfg.fitOnData;
    this.updates = 0;
    this.polls = 0;    // completed polls (version checked, new data and focus applied): tests wait on it
    this.lastApplyMs = null;
    this.liveAt = null;  // wall-clock ms when the first data was drawn
    this.failures = 0;
    this.labels = [];  // permanent offset tooltips, shown from labelMinZoom on
    var self = this;
    // one pane per layer, stacked in the page's layer order: with one SVG per pane, a layer's updated features
    // stay below the layers above it (Leaflet's default pane would stack by the time of drawing)
    (cfg.order || Object.keys(groups)).forEach(function (k, i) {
      if (!map.getPane("geoloc-" + k)) map.createPane("geoloc-" + k).style.zIndex = String(401 + i);
    });
    Object.keys(groups).forEach(function (k) { self.items[k] = {}; });
    // The first view: the whole track (or, after a reload, where the analyst left the map: the app sends that as
    // the page's first focus). The page often starts in a panel that has no size yet (0 x 0 px): a fit then is
    // zoom 0, the whole world, and Leaflet keeps it when the panel gets its size. So the view is placed once the
    // map has a size, and the container's size is watched (Leaflet itself only hears the window's resize).
    this.placed = false;
    this.firstBounds = cfg.bounds ? L.latLngBounds(cfg.bounds).pad(0.03) : null;
    this.viewTimer = null;
    this._place();
    if (window.ResizeObserver) {
      new ResizeObserver(function () { map.invalidateSize({ animate: false }); self._place(); }).observe(map.getContainer());
    }
    map.on("resize", function () { self._place(); });
    map.on("moveend", function () { self._remember(); });
    var legend = document.getElementById("geoloc-legend");
    if (legend && (window.innerWidth < 560 || window.innerHeight < 420)) legend.open = false;  // small panel iframe
    this.statusBox = this._statusControl();
    this._downloadsControl();
    this._zoomClass();
    map.on("zoomend", function () { self._zoomClass(); });
    window.geolocLiveMap = this;  // for tests and the benchmark
    if (!this._initial()) this._tick();
  }

  var MIN_SIZE_PX = 20;  // below this the map has no real size yet: no view is placed
  var MIN_REMEMBERED_ZOOM = 5;  // a view zoomed out further than this is not kept for a reload

  LiveMap.prototype._sized = function () {
    var s = this.map.getSize();
    return s.x >= MIN_SIZE_PX && s.y >= MIN_SIZE_PX;
  };

  /* The first view, once the map has a size: the track's bounds (else the first data's, `_fit`), unless the app's
     focus placed it already. An animated fit would swallow an early setView, so none is animated. */
  LiveMap.prototype._place = function () {
    if (this.placed || !this._sized()) return;
    if (this.firstBounds) {
      this.map.fitBounds(this.firstBounds, { animate: false, maxZoom: 19 });
    } else {
      this.fitted = false;
      this._fit();
      if (!this.fitted) return;  // no data yet: the first layers fit it
    }
    this.placed = true;
  };

  var VIEW_REPORT_MS = 600;  // the view is reported once the analyst stopped moving the map for this long

  /* Tell the app where the map is (the side panel's map only: a map in a tab of its own is another view), so a
     reload of the app's tab opens the map there again. */
  LiveMap.prototype._remember = function () {
    if (!this.placed || !this._sized() || !this.cfg.client || window.self === window.top) return;
    var self = this;
    clearTimeout(this.viewTimer);
    this.viewTimer = setTimeout(function () {
      var c = self.map.getCenter();
      var z = self.map.getZoom();
      if (z < MIN_REMEMBERED_ZOOM) return;
      fetch(self.cfg.api + "/view", {
        method: "POST", headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ client: self.cfg.client, lat: c.lat, lon: c.lng, zoom: z })
      }).catch(function () { /* the app keeps the last view it heard */ });
    }, VIEW_REPORT_MS);
  };

  /* The layers the page came with (map_page.INITIAL_ID): drawn now, the polling starts after one interval. */
  LiveMap.prototype._initial = function () {
    var box = document.getElementById("geoloc-initial");
    var data = null;
    try { data = box ? JSON.parse(box.textContent) : null; } catch (e) { data = null; }
    if (!data || !data.layers) return false;
    var self = this;
    this._take(data.layers);
    this._focus(data.focus);
    this._polled();
    setTimeout(function () { self._tick(); }, this.cfg.pollMs);
    return true;
  };

  LiveMap.prototype._zoomClass = function () {
    var c = this.map.getContainer();
    if (this.map.getZoom() >= this.cfg.labelMinZoom) c.classList.remove("geoloc-far");
    else c.classList.add("geoloc-far");
  };

  LiveMap.prototype._statusControl = function () {
    var box = el("div", "geoloc-status", "connecting...");
    var Ctl = L.Control.extend({ onAdd: function () { return box; } });
    new Ctl({ position: "bottomleft" }).addTo(this.map);
    return box;
  };

  LiveMap.prototype._downloadsControl = function () {
    var cfg = this.cfg;
    if (!cfg.downloads || !cfg.downloads.length) return;
    var box = el("div", "geoloc-downloads leaflet-bar");
    box.appendChild(el("div", "geoloc-downloads-title", "Exports"));
    cfg.downloads.forEach(function (d) {
      var a = el("a", "geoloc-download", d.label || d.name);
      a.href = withClient(cfg.download + "/" + encodeURIComponent(d.name), cfg);
      a.setAttribute("data-name", d.name);
      box.appendChild(a);
    });
    L.DomEvent.disableClickPropagation(box);
    var Ctl = L.Control.extend({ onAdd: function () { return box; } });
    new Ctl({ position: "topleft" }).addTo(this.map);
  };

  LiveMap.prototype._setStatus = function (text, bad) {
    this.statusBox.textContent = text;
    this.statusBox.classList.toggle("geoloc-status-bad", !!bad);
  };

  LiveMap.prototype._tick = function () {
    var self = this;
    var cfg = this.cfg;
    fetch(withClient(cfg.api + "/version", cfg), { cache: "no-store" })
      .then(function (r) { if (!r.ok) throw new Error("HTTP " + r.status); return r.json(); })
      .then(function (v) {
        var work = (v.version !== self.version) ? self.refresh() : Promise.resolve();
        return work.then(function () { self._focus(v.focus); });
      })
      .then(function () { self._polled(); })
      .catch(function (e) {
        self.failures += 1;
        self._setStatus("server not reachable, retrying (" + e.message + ")", true);
      })
      .then(function () {
        setTimeout(function () { self._tick(); }, self.failures ? Math.min(5000, cfg.pollMs * (1 + self.failures)) : cfg.pollMs);
      });
  };

  /* A poll (or the page's own first layers) is done: version checked, new data and focus applied. */
  LiveMap.prototype._polled = function () {
    this.failures = 0;
    this.polls += 1;
    if (this.liveAt === null && this.count("track") > 0) this.liveAt = Date.now();  // the benchmark's "map live"
    this._setStatus("live" + (this.lastApplyMs !== null ? " \u00b7 update " + this.lastApplyMs.toFixed(0) + " ms" : ""));
  };

  LiveMap.prototype._focus = function (f) {
    if (!f || f.seq === this.focusSeq) return;
    this.focusSeq = f.seq;
    if (isFinite(f.lat) && isFinite(f.lon)) {
      var z = (f.zoom === null || f.zoom === undefined) ? this.map.getZoom() : f.zoom;
      this.map.setView([f.lat, f.lon], z, { animate: false });  // an animated view change can be dropped mid-zoom
      this.fitted = true;
      if (f.zoom !== null && f.zoom !== undefined) this.placed = true;  // the app's view wins over the first one
    }
  };

  LiveMap.prototype.refresh = function () {
    var self = this;
    var cfg = this.cfg;
    var known = Object.keys(this.known).map(function (k) { return k + ":" + self.known[k]; }).join(",");
    var url = withClient(cfg.api + "/layers.geojson", cfg);
    url += (url.indexOf("?") < 0 ? "?" : "&") + "known=" + encodeURIComponent(known);
    return fetch(url, { cache: "no-store" })
      .then(function (r) { if (!r.ok) throw new Error("HTTP " + r.status); return r.json(); })
      .then(function (res) { self._take(res); });
  };

  /* An /api/layers.geojson answer (or the page's first layers): applied, timed, and the first view fitted. */
  LiveMap.prototype._take = function (res) {
    var t0 = performance.now();
    var changed = this.apply(res);
    this.version = res.version;
    if (changed) {
      this.updates += 1;
      this.lastApplyMs = performance.now() - t0;
    }
    if (!this.fitted) this._fit();
  };

  LiveMap.prototype._fit = function () {
    var b = null;
    var order = ["track"].concat(Object.keys(this.groups));
    for (var i = 0; i < order.length && !b; i++) {
      var g = this.groups[order[i]];
      if (g && g.getLayers().length) {
        var gb = g.getBounds();
        if (gb.isValid()) b = gb;
      }
    }
    if (b && this._sized()) {
      this.map.fitBounds(b.pad(0.05), { maxZoom: 19, animate: false });
      this.fitted = this.placed = true;
    }
  };

  /* res = {version, layers: {name: {hash, data | null}}}; data null = unchanged. Returns whether anything changed. */
  LiveMap.prototype.apply = function (res) {
    var self = this;
    var changed = false;
    var layers = res.layers || {};
    var stale = false;
    Object.keys(layers).forEach(function (name) {
      var entry = layers[name];
      if (!self.groups[name]) return;
      if (entry.data) {
        self._applyLayer(name, entry.data);
        changed = true;
      } else if (entry.delta) {
        if (entry.delta.from !== self.known[name]) { delete self.known[name]; stale = true; return; }
        self._applyDelta(name, entry.delta);
        changed = true;
      }
      self.known[name] = entry.hash;
    });
    if (stale) res.version = null;  // a delta from content we do not have: fetch that layer whole next time
    Object.keys(this.known).forEach(function (name) {  // layers the provider no longer has
      if (!(name in layers)) { self._applyLayer(name, { type: "FeatureCollection", features: [] }); delete self.known[name]; changed = true; }
    });
    return changed;
  };

  LiveMap.prototype._applyLayer = function (name, fc) {
    var group = this.groups[name];
    var old = this.items[name] || {};
    var next = {};
    var feats = (fc && fc.features) || [];
    var manyLabels = name === "matches" && feats.length > 600;
    for (var i = 0; i < feats.length; i++) {
      var f = feats[i];
      var key = keyOf(f, i);
      var json = JSON.stringify(f);
      var prev = old[key];
      if (prev && prev.json === json) { next[key] = prev; delete old[key]; continue; }
      var lyr = this._make(name, f, manyLabels);
      var after = replaced(prev && prev.layer, lyr);
      if (prev) { group.removeLayer(prev.layer); delete old[key]; }
      if (lyr) { group.addLayer(lyr); next[key] = { json: json, layer: lyr }; after(); }
    }
    Object.keys(old).forEach(function (k) { group.removeLayer(old[k].layer); });
    this.items[name] = next;
  };

  function keyOf(f, i) {
    return (f.id !== undefined && f.id !== null) ? "id:" + f.id : "ix:" + i;
  }

  /* delta = {upsert: [features], remove: [keys]}: only what changed since the content the page has */
  LiveMap.prototype._applyDelta = function (name, delta) {
    var group = this.groups[name];
    var items = this.items[name] || (this.items[name] = {});
    var many = name === "matches" && Object.keys(items).length > 600;
    (delta.remove || []).forEach(function (k) {
      if (items[k]) { group.removeLayer(items[k].layer); delete items[k]; }
    });
    for (var i = 0; i < (delta.upsert || []).length; i++) {
      var f = delta.upsert[i];
      var key = keyOf(f, i);
      var json = JSON.stringify(f);
      var prev = items[key];
      if (prev && prev.json === json) continue;
      var lyr = this._make(name, f, many);
      var after = replaced(prev && prev.layer, lyr);
      if (prev) { group.removeLayer(prev.layer); delete items[key]; }
      if (lyr) { group.addLayer(lyr); items[key] = { json: json, layer: lyr }; after(); }
    }
  };

  LiveMap.prototype.count = function (name) {
    return Object.keys(this.items[name] || {}).length;
  };

  LiveMap.prototype._select = function (p) {
    var cfg = this.cfg;
    if (p.object_id === null || p.object_id === undefined) return;
    fetch(cfg.api + "/select", {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ client: cfg.client, object_id: p.object_id })
    }).catch(function () { /* the next poll shows the server state */ });
  };

  LiveMap.prototype._make = function (name, f, manyLabels) {
    var self = this;
    var cfg = this.cfg;
    var C = cfg.colors;
    var p = f.properties || {};
    var g = f.geometry;
    if (!g) return null;
    var latlng = g.type === "Point" ? L.latLng(g.coordinates[1], g.coordinates[0]) : null;
    var pane = this.map.getPane("geoloc-" + name) ? "geoloc-" + name : "overlayPane";
    var lyr = null;
    if (name === "track") {
      lyr = L.geoJSON(f, { style: { color: C.track, weight: 3, opacity: 0.8 }, interactive: false, pane: pane });
    } else if (name === "vehicle") {
      if (g.type === "Point") {
        lyr = L.circleMarker(latlng, { radius: 6, color: "#ffffff", weight: 2, fillColor: C.vehicle, fillOpacity: 1, pane: pane });
        lyr.bindPopup(popupContent(name, p), POPUP);
      } else {
        lyr = L.geoJSON(f, { style: { color: C.fov, weight: 1, fillColor: C.fov, fillOpacity: 0.22 }, interactive: false, pane: pane });
      }
    } else if (name === "estimates" && latlng) {
      var col = cfg.statusColors[p.review_status] || "#555555";
      var parts = [];
      if (isFinite(p.sigma_m) && p.sigma_m > 0) {
        parts.push(L.circle(latlng, { radius: p.sigma_m, color: col, weight: 1, opacity: 0.8, fillColor: col, fillOpacity: 0.12, interactive: false, pane: pane }));
      }
      var dot = L.circleMarker(latlng, {
        radius: p.selected ? 8 : 5.5, color: p.selected ? C.selected : "#ffffff", weight: p.selected ? 3 : 1.5,
        fillColor: col, fillOpacity: 0.95, className: "geoloc-estimate", pane: pane
      });
      dot.bindPopup(popupContent(name, p), POPUP);
      dot.on("click", function () { self._select(p); });
      parts.push(dot);
      lyr = L.layerGroup(parts);
      lyr.geolocDot = dot;
    } else if (name === "truth" && latlng) {
      lyr = L.circleMarker(latlng, { radius: 7, color: C.truth, weight: 2.5, fill: true, fillOpacity: 0, className: "geoloc-truth", pane: pane });
      lyr.bindPopup(popupContent(name, p), POPUP);
    } else if (name === "nvdb" && latlng) {
      var own = p.egengeometri !== false;
      lyr = L.circleMarker(latlng, {
        radius: 5, color: C.nvdb, weight: own ? 1.5 : 2, dashArray: own ? null : "3 3",
        fillColor: own ? C.nvdb : "#ffffff", fillOpacity: own ? 0.9 : 0.6, className: "geoloc-nvdb", pane: pane
      });
      lyr.bindPopup(popupContent(name, p), POPUP);
    } else if (name === "matches" && g.type === "LineString") {
      var ll = g.coordinates.map(function (c) { return [c[1], c[0]]; });
      lyr = L.polyline(ll, { color: C.matches, weight: p.exceeds ? 2.5 : 1.5, dashArray: "5 4", opacity: 0.9, className: "geoloc-match", pane: pane });
      var label = num(p.offset_m, 2, " m");
      if (label !== null) {
        lyr.bindTooltip(el("span", null, label), { permanent: !manyLabels, direction: "right", offset: [10, 0], className: "geoloc-offset", opacity: 0.9 });
      }
      lyr.bindPopup(popupContent(name, p), POPUP);
      lyr.on("click", function () { self._select(p); });
    } else {
      lyr = L.geoJSON(f, { pane: pane });
    }
    return lyr;
  };

  window.GeolocLiveMap = {
    start: function (map, groups, cfg) { return new LiveMap(map, groups, cfg); }
  };
})();
