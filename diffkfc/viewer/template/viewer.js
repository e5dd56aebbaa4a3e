// diffkfc viewer: plays the motions embedded in #diffkfc-data with three.js (global THREE).
//
// Data (see diffkfc/viewer/motions.py): {title, motions: [...], failed: [...]}, each motion
// with its joints as base64 little-endian int16/int32 millimetres, [length, J, 3], y up.
// One View per shown motion (one in single mode, the checked ones in grid mode); all views
// show the same frame number (a motion shorter than the timeline holds its last pose).
// Test API: window.diffkfc (bottom of this file).
(function () {
  "use strict";

  const BODY = 0x1f5fa8, KEY = 0xd9480f, TRAIL = 0x7a8190;
  const MAX_VIEWS = 12; // browsers allow about 16 WebGL contexts per page
  const data = JSON.parse(document.getElementById("diffkfc-data").textContent);
  const $ = (id) => document.getElementById(id);

  // ------------------------------------------------------------------ motion data
  function decodeJoints(blob) {
    const bin = atob(blob.b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    const ints = blob.dtype === "i2" ? new Int16Array(bytes.buffer) : new Int32Array(bytes.buffer);
    const [t, j, c] = blob.shape;
    if (ints.length !== t * j * c || c !== 3) throw new Error("joint data do not match their shape " + blob.shape);
    return ints;
  }

  const motions = data.motions.map((m, index) => {
    const ints = decodeJoints(m.joints);
    const J = m.joints.shape[1], T = m.joints.shape[0], s = m.joints.scale;
    const pos = new Float32Array(ints.length);
    for (let i = 0; i < ints.length; i++) pos[i] = ints[i] * s;
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < pos.length; i += 3)
      for (let c = 0; c < 3; c++) { lo[c] = Math.min(lo[c], pos[i + c]); hi[c] = Math.max(hi[c], pos[i + c]); }
    let reach = 0; // largest horizontal distance of a joint from the root
    for (let f = 0; f < T; f++)
      for (let k = 0; k < J; k++) {
        const a = (f * J + k) * 3, r = f * J * 3;
        reach = Math.max(reach, Math.hypot(pos[a] - pos[r], pos[a + 2] - pos[r + 2]));
      }
    const height = Math.max(hi[1] - lo[1], 0.5);
    const keys = new Set(m.keyframes);
    return { meta: m, index, ints, pos, J, T, scale: s, lo, hi, floor: lo[1], height, reach, keys,
      bones: m.parents.map((p, k) => [p, k]).filter(([p]) => p >= 0) };
  });

  function poseOf(m, f) {
    if (!Number.isInteger(f) || f < 0 || f >= m.T) throw new RangeError(`frame must be an integer in [0, ${m.T}), got ${f}`);
    const out = [];
    for (let k = 0; k < m.J; k++) {
      const a = (f * m.J + k) * 3;
      out.push([m.ints[a] * m.scale, m.ints[a + 1] * m.scale, m.ints[a + 2] * m.scale]);
    }
    return out;
  }

  // ------------------------------------------------------------------ state
  const state = {
    mode: "single", current: 0, frame: 0, playing: true, speed: 1, acc: 0, last: null,
    follow: false, ghosts: true, trail: true,
    grid: new Set(motions.slice(0, MAX_VIEWS).map((m) => m.index)),
    views: [],
  };

  // ------------------------------------------------------------------ one 3D view
  const UP = new THREE.Vector3(0, 1, 0);
  const tmp = { m: new THREE.Matrix4(), q: new THREE.Quaternion(), s: new THREE.Vector3(), a: new THREE.Vector3(),
    b: new THREE.Vector3(), d: new THREE.Vector3() };
  const sphere = new THREE.SphereGeometry(1, 12, 8);
  const cylinder = new THREE.CylinderGeometry(1, 1, 1, 8, 1);

  function setJoint(mesh, i, pos, off, r) {
    tmp.a.set(pos[off], pos[off + 1], pos[off + 2]);
    mesh.setMatrixAt(i, tmp.m.compose(tmp.a, tmp.q.identity(), tmp.s.set(r, r, r)));
  }

  function setBone(mesh, i, pos, pa, pb, r) {
    tmp.a.set(pos[pa], pos[pa + 1], pos[pa + 2]);
    tmp.b.set(pos[pb], pos[pb + 1], pos[pb + 2]);
    tmp.d.subVectors(tmp.b, tmp.a);
    const len = tmp.d.length();
    if (len > 1e-9) tmp.q.setFromUnitVectors(UP, tmp.d.divideScalar(len)); else tmp.q.identity();
    tmp.a.add(tmp.b).multiplyScalar(0.5);
    mesh.setMatrixAt(i, tmp.m.compose(tmp.a, tmp.q, tmp.s.set(r, len, r)));
  }

  function figure(m, frames, material, jointR, boneR) {
    const nb = Math.max(1, m.bones.length * frames.length), nj = m.J * frames.length;
    const joints = new THREE.InstancedMesh(sphere, material, nj);
    const bones = new THREE.InstancedMesh(cylinder, material, nb);
    bones.count = m.bones.length * frames.length;
    const set = (fs) => {
      fs.forEach((f, n) => {
        const base = f * m.J * 3;
        for (let k = 0; k < m.J; k++) setJoint(joints, n * m.J + k, m.pos, base + 3 * k, jointR);
        m.bones.forEach(([p, k], b) => setBone(bones, n * m.bones.length + b, m.pos, base + 3 * p, base + 3 * k, boneR));
      });
      joints.instanceMatrix.needsUpdate = true;
      bones.instanceMatrix.needsUpdate = true;
      joints.computeBoundingSphere(); bones.computeBoundingSphere();
    };
    set(frames);
    const group = new THREE.Group();
    group.add(joints, bones);
    return { group, joints, bones, set };
  }

  class View {
    constructor(m, parent) {
      this.m = m;
      this.el = document.createElement("div");
      this.el.className = "view";
      this.el.dataset.motion = m.meta.id;
      this.el.innerHTML = '<div class="label"></div><div class="badge">keyframe</div>';
      this.el.querySelector(".label").innerHTML = `<b></b> <span></span>`;
      this.el.querySelector(".label b").textContent = m.meta.id;
      this.el.querySelector(".label span").textContent = m.meta.text;
      parent.appendChild(this.el);
      try {
        this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
      } catch (err) {
        console.warn("diffkfc viewer: no WebGL:", err.message);
        const note = document.createElement("div");
        note.className = "nogl";
        note.textContent = "This browser gives no WebGL context, so the 3D view is off; the timeline and table still work.";
        this.el.appendChild(note);
        this.renderer = null;
        return;
      }
      this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
      this.renderer.setClearColor(0xfafbfc, 1);
      this.el.insertBefore(this.renderer.domElement, this.el.firstChild);
      this.build();
      this.resizer = new ResizeObserver(() => this.resize());
      this.resizer.observe(this.el);
      this.resize();
    }

    build() {
      const m = this.m, s = m.height / 1.7; // sizes scale with the body
      const scene = (this.scene = new THREE.Scene());
      scene.add(new THREE.HemisphereLight(0xffffff, 0x8a8f99, 2.2));
      const sun = new THREE.DirectionalLight(0xffffff, 1.6);
      sun.position.set(2, 5, 3);
      scene.add(sun);
      // floor grid over the whole motion, 0.5 m cells (coarser for long journeys)
      const span = Math.max(m.hi[0] - m.lo[0], m.hi[2] - m.lo[2]) + 2 * Math.max(m.reach, 0.5) + 1;
      const cell = span > 40 ? 5 : span > 12 ? 1 : 0.5;
      const cells = Math.ceil(span / cell / 2) * 2;
      const grid = new THREE.GridHelper(cells * cell, cells, 0xb8bec8, 0xdde1e6);
      const cx = Math.round((m.lo[0] + m.hi[0]) / 2 / cell) * cell, cz = Math.round((m.lo[2] + m.hi[2]) / 2 / cell) * cell;
      grid.position.set(cx, m.floor, cz);
      scene.add(grid);
      // root trajectory, just above the floor
      const trail = new Float32Array(m.T * 3);
      for (let f = 0; f < m.T; f++) {
        const r = f * m.J * 3;
        trail.set([m.pos[r], m.floor + 0.003, m.pos[r + 2]], f * 3);
      }
      const tg = new THREE.BufferGeometry();
      tg.setAttribute("position", new THREE.Float32BufferAttribute(trail, 3));
      this.trail = new THREE.Line(tg, new THREE.LineDashedMaterial({ color: TRAIL, dashSize: 0.06 * s, gapSize: 0.04 * s }));
      this.trail.computeLineDistances();
      scene.add(this.trail);
      // keyframe ghosts at their frames and places, and the body
      const ghostMat = new THREE.MeshLambertMaterial({ color: KEY, transparent: true, opacity: 0.28, depthWrite: false });
      this.ghosts = figure(m, m.meta.keyframes, ghostMat, 0.022 * s, 0.013 * s).group;
      scene.add(this.ghosts);
      this.bodyMat = new THREE.MeshLambertMaterial({ color: BODY });
      this.body = figure(m, [0], this.bodyMat, 0.03 * s, 0.019 * s);
      scene.add(this.body.group);
      // camera: the gif's view (azimuth -60 deg, elevation 15 deg), fitting the motion
      this.camera = new THREE.PerspectiveCamera(35, 1, 0.01, 2000);
      this.controls = new THREE.OrbitControls(this.camera, this.renderer.domElement);
      this.controls.addEventListener("change", () => (this.dirty = true));
      this.frameCamera(false);
      this.dirty = true;
    }

    // Point the camera at the whole motion (follow off) or at the body (follow on).
    frameCamera(follow) {
      const m = this.m;
      const centre = follow ? this.rootAt(this.shownFrame()) : new THREE.Vector3((m.lo[0] + m.hi[0]) / 2, 0, (m.lo[2] + m.hi[2]) / 2);
      centre.y = m.floor + m.height * 0.45;
      const radius = follow ? Math.max(m.reach, m.height * 0.6) * 1.4
        : 0.4 * Math.hypot(m.hi[0] - m.lo[0], m.hi[1] - m.lo[1], m.hi[2] - m.lo[2]) + 0.1;
      const dist = radius / Math.sin((this.camera.fov * Math.PI) / 360);
      const az = (-60 * Math.PI) / 180, el = (15 * Math.PI) / 180;
      // matplotlib's view (x right, -z into the screen, y up) seen from azimuth az
      this.camera.position.set(centre.x + dist * Math.cos(el) * Math.cos(az), centre.y + dist * Math.sin(el),
        centre.z - dist * Math.cos(el) * Math.sin(az));
      this.controls.target.copy(centre);
      this.controls.update();
      this.dirty = true;
    }

    rootAt(f) {
      const r = f * this.m.J * 3;
      return new THREE.Vector3(this.m.pos[r], 0, this.m.pos[r + 2]);
    }

    shownFrame() { return Math.min(state.frame, this.m.T - 1); }

    update() {
      if (!this.renderer) return;
      const f = this.shownFrame();
      if (f !== this.drawnFrame) {
        this.body.set([f]);
        this.drawnFrame = f;
        this.dirty = true;
      }
      const onKey = this.m.keys.has(f);
      this.bodyMat.color.setHex(onKey ? KEY : BODY);
      this.el.classList.toggle("on-key", onKey);
      this.ghosts.visible = state.ghosts;
      this.trail.visible = state.trail;
      if (state.follow) { // keep the orbit offset, move the target with the root
        const target = this.rootAt(f);
        target.y = this.controls.target.y;
        const delta = target.sub(this.controls.target);
        if (delta.lengthSq() > 0) {
          this.camera.position.add(delta);
          this.controls.target.add(delta);
          this.controls.update();
        }
      }
      this.dirty = true;
    }

    resize() {
      if (!this.renderer) return;
      const w = Math.max(1, this.el.clientWidth), h = Math.max(1, this.el.clientHeight);
      this.renderer.setSize(w, h, false);
      this.camera.aspect = w / h;
      this.camera.updateProjectionMatrix();
      this.dirty = true;
    }

    render() {
      if (this.renderer && this.dirty) {
        this.renderer.render(this.scene, this.camera);
        this.dirty = false;
      }
    }

    // Joint positions of the drawn body, read back from the scene (for tests).
    drawn() {
      if (!this.renderer) return null;
      const out = [], p = new THREE.Vector3();
      for (let k = 0; k < this.m.J; k++) {
        this.body.joints.getMatrixAt(k, tmp.m);
        p.setFromMatrixPosition(tmp.m);
        out.push([p.x, p.y, p.z]);
      }
      return out;
    }

    dispose() {
      if (this.resizer) this.resizer.disconnect();
      if (this.controls) this.controls.dispose();
      if (this.renderer) { this.renderer.dispose(); this.renderer.forceContextLoss(); }
      this.el.remove();
    }
  }

  // ------------------------------------------------------------------ page
  function shown() {
    if (state.mode === "single") return [motions[state.current]];
    return motions.filter((m) => state.grid.has(m.index));
  }

  function timelineLength() {
    return Math.max(1, ...shown().map((m) => m.T));
  }

  function buildViews() {
    state.views.forEach((v) => v.dispose());
    const list = shown();
    const box = $("views");
    const cols = state.mode === "single" ? 1 : Math.ceil(Math.sqrt(list.length));
    box.style.gridTemplateColumns = `repeat(${cols}, minmax(0, 1fr))`;
    box.style.gridTemplateRows = `repeat(${Math.max(1, Math.ceil(list.length / cols))}, minmax(0, 1fr))`;
    state.views = list.map((m) => new View(m, box));
    if (state.follow) state.views.forEach((v) => v.renderer && v.frameCamera(true));
    $("mode-single").setAttribute("aria-pressed", String(state.mode === "single"));
    $("mode-grid").setAttribute("aria-pressed", String(state.mode === "grid"));
    buildTimeline();
    refresh();
  }

  function buildTimeline() {
    const m = motions[state.current], T = timelineLength();
    const scrub = $("scrub");
    scrub.max = String(T - 1);
    state.frame = Math.min(state.frame, T - 1);
    const ticks = $("ticks");
    ticks.textContent = "";
    ticks.dataset.motion = m.meta.id;
    for (const k of m.meta.keyframes) {
      const t = document.createElement("span");
      t.className = "tick";
      t.dataset.frame = String(k);
      t.style.left = T > 1 ? `${(100 * k) / (T - 1)}%` : "0";
      t.title = `keyframe at frame ${k} (${m.meta.id})`;
      t.addEventListener("click", () => setFrame(k));
      ticks.appendChild(t);
    }
    const p = $("prompt");
    p.textContent = "";
    const id = document.createElement("span");
    id.className = "id";
    id.textContent = state.mode === "grid" ? `${shown().length} motions · ticks: ${m.meta.id}` : m.meta.id;
    p.append(id, document.createTextNode(m.meta.text));
  }

  function refresh() {
    const T = timelineLength(), m = motions[state.current], f = state.frame;
    $("scrub").value = String(f);
    const fps = m.meta.fps, onKey = m.keys.has(f);
    $("readout").innerHTML = "";
    $("readout").append(`frame ${f} / ${T - 1} · ${(f / fps).toFixed(2)} s`);
    if (onKey) {
      const k = document.createElement("span");
      k.className = "key";
      k.textContent = " · keyframe";
      $("readout").append(k);
    }
    $("play").classList.toggle("playing", state.playing);
    $("play").setAttribute("aria-label", state.playing ? "pause" : "play");
    state.views.forEach((v) => v.update());
    document.querySelectorAll("#motions tbody tr.motion").forEach((tr) =>
      tr.classList.toggle("selected", Number(tr.dataset.index) === state.current));
  }

  function setFrame(i) {
    const T = timelineLength();
    const f = Math.round(Number(i));
    if (!Number.isFinite(f)) throw new TypeError(`frame must be a number, got ${i}`);
    state.frame = Math.max(0, Math.min(T - 1, f));
    state.acc = 0;
    refresh();
    renderNow();
    return state.frame;
  }

  function select(which) {
    const m = typeof which === "number" ? motions[which] : motions.find((x) => x.meta.id === which);
    if (!m) throw new RangeError(`no motion ${JSON.stringify(which)}; have ${motions.map((x) => x.meta.id).join(", ")}`);
    state.current = m.index;
    if (state.mode === "grid" && !state.grid.has(m.index)) {
      if (state.grid.size >= MAX_VIEWS) state.grid.delete(state.grid.values().next().value); // the oldest goes
      state.grid.add(m.index);
      syncChecks();
    }
    if (state.mode === "single" || state.views.every((v) => v.m !== m)) buildViews(); else { buildTimeline(); refresh(); }
    return m.meta.id;
  }

  function setMode(mode) {
    if (mode !== "single" && mode !== "grid") throw new RangeError(`mode must be "single" or "grid", got ${mode}`);
    state.mode = mode;
    if (mode === "grid" && state.grid.size === 0) state.grid.add(state.current);
    buildViews();
    return mode;
  }

  function setGrid(ids) {
    const want = ids.map((id) => {
      const m = motions.find((x) => x.meta.id === id);
      if (!m) throw new RangeError(`no motion ${JSON.stringify(id)}`);
      return m.index;
    });
    if (want.length > MAX_VIEWS) throw new RangeError(`grid mode shows at most ${MAX_VIEWS} motions, got ${want.length}`);
    state.grid = new Set(want);
    syncChecks();
    if (state.mode === "grid") buildViews();
  }

  function play(on) {
    state.playing = on === undefined ? !state.playing : Boolean(on);
    state.last = null;
    refresh();
    return state.playing;
  }

  function setSpeed(s) {
    const v = Number(s);
    if (!(v > 0)) throw new RangeError(`speed must be > 0, got ${s}`);
    state.speed = v;
    $("speed").value = String(v);
    return v;
  }

  function setFollow(on) {
    state.follow = Boolean(on);
    $("follow").checked = state.follow;
    state.views.forEach((v) => v.renderer && v.frameCamera(state.follow));
    refresh();
  }

  function renderNow() { state.views.forEach((v) => v.render()); }

  function loop(now) {
    if (state.playing && state.last !== null) {
      const fps = motions[state.current].meta.fps, T = timelineLength();
      state.acc += ((now - state.last) / 1000) * fps * state.speed;
      const steps = Math.floor(state.acc);
      if (steps > 0) {
        state.acc -= steps;
        state.frame = (state.frame + steps) % T;
        refresh();
      }
    }
    state.last = now;
    renderNow();
    requestAnimationFrame(loop);
  }

  // ------------------------------------------------------------------ table
  function cell(tr, text, cls) {
    const td = document.createElement("td");
    td.textContent = text;
    if (cls) td.className = cls;
    tr.appendChild(td);
    return td;
  }

  function syncChecks() {
    document.querySelectorAll("#motions tbody input[type=checkbox]").forEach((c) => (c.checked = state.grid.has(Number(c.dataset.index))));
  }

  function buildTable() {
    const body = document.querySelector("#motions tbody");
    for (const m of motions) {
      const meta = m.meta, tr = document.createElement("tr");
      tr.className = "motion";
      tr.dataset.index = String(m.index);
      tr.dataset.id = meta.id;
      const td = document.createElement("td"), box = document.createElement("input");
      box.type = "checkbox";
      box.dataset.index = String(m.index);
      box.title = "show in grid mode";
      box.addEventListener("click", (e) => e.stopPropagation());
      box.addEventListener("change", () => {
        if (box.checked && state.grid.size >= MAX_VIEWS) { box.checked = false; return; }
        box.checked ? state.grid.add(m.index) : state.grid.delete(m.index);
        if (state.mode === "grid") buildViews();
      });
      td.appendChild(box);
      tr.appendChild(td);
      cell(tr, meta.id);
      cell(tr, meta.text);
      cell(tr, String(meta.length), "num");
      cell(tr, String(meta.seed), "num");
      cell(tr, meta.keyframes.length ? `${meta.keyframes.length}: ${meta.keyframes.join(", ")}` : "none").title = meta.keyframes.join(", ");
      cell(tr, (meta.settings && meta.settings.mode) || "");
      cell(tr, meta.status, `status-${meta.status}`).title = meta.message || "";
      tr.title = JSON.stringify(meta.settings);
      tr.addEventListener("click", () => select(m.index));
      body.appendChild(tr);
    }
    for (const f of data.failed) {
      const tr = document.createElement("tr");
      tr.className = "failed";
      cell(tr, "");
      cell(tr, f.id);
      cell(tr, f.message || "(no motion file)");
      for (let i = 0; i < 4; i++) cell(tr, "");
      cell(tr, f.status, `status-${f.status}`);
      body.appendChild(tr);
    }
    syncChecks();
  }

  // ------------------------------------------------------------------ controls
  function wire() {
    $("title").textContent = data.title;
    $("mode-single").addEventListener("click", () => setMode("single"));
    $("mode-grid").addEventListener("click", () => setMode("grid"));
    $("play").addEventListener("click", () => play());
    $("prev").addEventListener("click", () => { play(false); setFrame(state.frame - 1); });
    $("next").addEventListener("click", () => { play(false); setFrame(state.frame + 1); });
    $("first").addEventListener("click", () => setFrame(0));
    $("last").addEventListener("click", () => setFrame(timelineLength() - 1));
    $("speed").addEventListener("change", (e) => setSpeed(e.target.value));
    $("follow").addEventListener("change", (e) => setFollow(e.target.checked));
    $("ghosts").addEventListener("change", (e) => { state.ghosts = e.target.checked; refresh(); });
    $("trail").addEventListener("change", (e) => { state.trail = e.target.checked; refresh(); });
    const scrub = $("scrub");
    scrub.addEventListener("input", () => setFrame(Number(scrub.value)));
    scrub.addEventListener("pointerdown", () => play(false));
    document.addEventListener("keydown", (e) => {
      const tag = e.target && e.target.tagName;
      if (tag === "SELECT" || (tag === "INPUT" && e.target.type !== "range" && e.target.type !== "checkbox")) return;
      const keys = {
        " ": () => play(), ArrowLeft: () => { play(false); setFrame(state.frame - 1); },
        ArrowRight: () => { play(false); setFrame(state.frame + 1); }, Home: () => setFrame(0),
        End: () => setFrame(timelineLength() - 1), f: () => setFollow(!state.follow),
        g: () => setMode("grid"), s: () => setMode("single"),
      };
      if (keys[e.key]) { e.preventDefault(); keys[e.key](); }
    });
  }

  // ------------------------------------------------------------------ start
  const hash = new URLSearchParams(location.hash.slice(1));
  if (hash.has("motion")) {
    const i = motions.findIndex((m) => m.meta.id === hash.get("motion"));
    if (i >= 0) state.current = i;
  }
  if (hash.get("mode") === "grid") state.mode = "grid";
  if (hash.has("paused")) state.playing = false;
  if (hash.has("frame")) state.frame = Math.max(0, Number(hash.get("frame")) | 0);
  // follow by default when some motion travels far for its size (the gif renderer's rule)
  state.follow = motions.some((m) => Math.max(m.hi[0] - m.lo[0], m.hi[2] - m.lo[2]) > 4 * Math.max(m.reach, m.height / 2));
  $("follow").checked = state.follow;
  wire();
  buildTable();
  buildViews();
  renderNow();
  requestAnimationFrame(loop);

  window.diffkfc = {
    /** The motions' metadata, in table order (id, text, length, fps, seed, keyframes, settings, status, ...). */
    motions: motions.map((m) => m.meta),
    /** The frame shown now (every view shows min(frame, its length - 1)). */
    get frame() { return state.frame; },
    get mode() { return state.mode; },
    get current() { return motions[state.current].meta.id; },
    get playing() { return state.playing; },
    get speed() { return state.speed; },
    get follow() { return state.follow; },
    /** Show frame i (clamped to the timeline); draws at once; returns the frame shown. */
    setFrame,
    /** Joint positions [[x, y, z] x J] in metres of frame i of the selected motion (or motion `which`). */
    pose(i, which) {
      const m = which === undefined ? motions[state.current]
        : typeof which === "number" ? motions[which] : motions.find((x) => x.meta.id === which);
      if (!m) throw new RangeError(`no motion ${JSON.stringify(which)}`);
      return poseOf(m, i);
    },
    /** The body's joint positions as drawn now in each view: [{id, joints}]. */
    drawn() { return state.views.map((v) => ({ id: v.m.meta.id, joints: v.drawn() })); },
    select, setMode, setGrid, play, setSpeed, setFollow,
    pause() { return play(false); },
    maxViews: MAX_VIEWS,
  };
})();
