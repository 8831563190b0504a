// The telepick operator console: two three.js views, the paper's buttons, live status.
// Everything arrives on one WebSocket from the ui service, which is a client of the bus.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/OrbitControls.js';
import { CSS2DRenderer, CSS2DObject } from 'three/addons/CSS2DRenderer.js';
import { PLYLoader } from 'three/addons/PLYLoader.js';
import { loadUrdf } from './urdf.js';

const $ = (id) => document.getElementById(id);
const CLIP = { min: new THREE.Vector3(-0.87, -0.62, -0.1), max: new THREE.Vector3(0.87, 0.62, 1.1) };
const GRIPPER_MAX_WIDTH = 0.085;
const GRIPPER_MAX_ANGLE = 0.8;

// -- a view: renderer, camera, controls, render on demand -----------------------------------
class View {
  constructor(host, labels) {
    this.host = host;
    this.renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(1);
    this.renderer.setClearColor(0x2b3036);
    this.renderer.localClippingEnabled = true;
    host.appendChild(this.renderer.domElement);
    this.labels = null;
    if (labels) {
      this.labels = new CSS2DRenderer();
      this.labels.domElement.style.position = 'absolute';
      this.labels.domElement.style.top = '0';
      this.labels.domElement.style.pointerEvents = 'none';
      host.appendChild(this.labels.domElement);
    }
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(50, 1, 0.02, 30);
    this.camera.up.set(0, 0, 1);
    this.camera.position.set(1.55, -1.75, 1.45);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.target.set(0, 0, 0.42);
    this.moving = 0;  // time of the last camera change
    this.controls.addEventListener('change', () => { this.moving = performance.now(); this.request(); });
    this.controls.update();
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(1, -1.5, 3);
    this.scene.add(sun);
    this.scene.add(cellOutline());
    this.dirty = true;
    this.continuous = false;
    this.afterRender = [];
    this.frames = 0;
    new ResizeObserver(() => this.resize()).observe(host);
    this.resize();
  }
  resize() {
    const w = Math.max(this.host.clientWidth, 1), h = Math.max(this.host.clientHeight, 1);
    this.renderer.setSize(w, h, false);
    this.labels?.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.request();
  }
  request() { this.dirty = true; }
  tick(now) {
    if (!this.dirty && !this.continuous) return;
    this.dirty = false;
    this.budget?.(now);
    this.renderer.render(this.scene, this.camera);
    this.labels?.render(this.scene, this.camera);
    this.frames += 1;
    const callbacks = this.afterRender;
    this.afterRender = [];
    for (const f of callbacks) f();
  }
}

function cellOutline() {
  const group = new THREE.Group();
  const box = new THREE.Box3(new THREE.Vector3(-0.9, -0.65, 0), new THREE.Vector3(0.9, 0.65, 1.2));
  group.add(new THREE.Box3Helper(box, 0x59636e));
  const grid = new THREE.GridHelper(1.8, 18, 0x4a535d, 0x3a424a);
  grid.rotation.x = Math.PI / 2;
  grid.scale.set(1, 1, 1.3 / 1.8);
  group.add(grid);
  const axes = new THREE.AxesHelper(0.15);
  group.add(axes);
  return group;
}

function clipPlanes() {
  return [
    new THREE.Plane(new THREE.Vector3(1, 0, 0), -CLIP.min.x), new THREE.Plane(new THREE.Vector3(-1, 0, 0), CLIP.max.x),
    new THREE.Plane(new THREE.Vector3(0, 1, 0), -CLIP.min.y), new THREE.Plane(new THREE.Vector3(0, -1, 0), CLIP.max.y),
    new THREE.Plane(new THREE.Vector3(0, 0, 1), -CLIP.min.z), new THREE.Plane(new THREE.Vector3(0, 0, -1), CLIP.max.z),
  ];
}

function rowMajor(values) {
  const m = new THREE.Matrix4();
  m.set(...values);
  return m;
}

// -- binary frames (see telepick.ui.display.pack_frame) --------------------------------------
const TYPED = { float32: Float32Array, uint8: Uint8Array, uint32: Uint32Array, float64: Float64Array };
function unpack(buffer) {
  const length = new DataView(buffer).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, length)));
  const base = 4 + length;
  const arrays = {};
  for (const a of header.arrays) {
    const count = a.shape.reduce((x, y) => x * y, 1);
    arrays[a.name] = new TYPED[a.type](buffer, base + a.offset, count);
  }
  return { header, arrays };
}

// -- state ----------------------------------------------------------------------------------
const state = {
  ws: null, status: null, detections: [], chosen: null, mode: 'normal', target: null,
  palette: [], templates: new Map(), cloud: null, mesh: null, show: 'auto', robots: [], world: null,
  picked: null, holdingFrom: null, lastRobot: null, cloudInfo: null,
};
const left = new View($('left'), true);
const right = new View($('right'), true);
const views = [left, right];

const cloudMaterial = new THREE.PointsMaterial({ size: 0.006, vertexColors: true, sizeAttenuation: true });
const meshMaterial = new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide });
const modelGroup = new THREE.Group();
left.scene.add(modelGroup);
const markers = new THREE.Group();
left.scene.add(markers);
const perceived = new THREE.Group();
right.scene.add(perceived);
const twinGroup = new THREE.Group();
twinGroup.visible = false;
left.scene.add(twinGroup);
const targetMarker = new THREE.Mesh(new THREE.SphereGeometry(0.012, 16, 12), new THREE.MeshBasicMaterial({ color: 0xffd400 }));
targetMarker.visible = false;
left.scene.add(targetMarker);
const targetRing = new THREE.Mesh(new THREE.RingGeometry(0.025, 0.035, 32), new THREE.MeshBasicMaterial({ color: 0xffd400, side: THREE.DoubleSide }));
targetMarker.add(targetRing);

function applyClipping() {
  const planes = $('cutaway').checked ? clipPlanes() : [];
  cloudMaterial.clippingPlanes = planes;
  meshMaterial.clippingPlanes = planes;
  cloudMaterial.needsUpdate = true;
  meshMaterial.needsUpdate = true;
  left.request();
}
$('cutaway').addEventListener('change', applyClipping);
applyClipping();

function showModel() {
  const mode = state.show;
  const useMesh = state.mesh && (mode === 'mesh' || mode === 'auto');
  if (state.cloud) state.cloud.visible = !useMesh;
  if (state.mesh) state.mesh.visible = !!useMesh;
  left.request();
}
for (const radio of document.querySelectorAll('input[name=show]')) {
  radio.addEventListener('change', () => { state.show = radio.value; showModel(); });
}
$('twin').addEventListener('change', () => { twinGroup.visible = $('twin').checked; left.request(); });

function onCloud(header, arrays) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(arrays.points, 3));
  geometry.setAttribute('color', new THREE.BufferAttribute(arrays.colours, 3, true));
  geometry.computeBoundingSphere();
  if (state.cloud) { modelGroup.remove(state.cloud); state.cloud.geometry.dispose(); }
  // Thinner clouds get bigger points so that the decimated model still looks closed.
  cloudMaterial.size = 0.008 * Math.sqrt(Math.max(1, header.total / Math.max(header.shown, 1)));
  state.cloud = new THREE.Points(geometry, cloudMaterial);
  modelGroup.add(state.cloud);
  state.cloudInfo = header;
  $('model-count').textContent = ` · ${header.shown.toLocaleString()} of ${header.total.toLocaleString()} points shown`;
  showModel();
  left.afterRender.push(() => send({ cmd: 'displayed', kind: 'cloud', seq: header.seq }));
}

function onMesh(header, arrays) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(arrays.vertices, 3));
  geometry.setAttribute('color', new THREE.BufferAttribute(arrays.colours, 3, true));
  geometry.setIndex(new THREE.BufferAttribute(arrays.triangles, 1));
  geometry.computeVertexNormals();
  geometry.computeBoundingSphere();
  if (state.mesh) { modelGroup.remove(state.mesh); state.mesh.geometry.dispose(); }
  state.mesh = new THREE.Mesh(geometry, meshMaterial);
  modelGroup.add(state.mesh);
  showModel();
  left.afterRender.push(() => send({ cmd: 'displayed', kind: 'mesh', seq: -1 }));
}

function onTemplate(header, arrays) {
  let object;
  if (arrays.vertices && arrays.triangles) {
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(arrays.vertices, 3));
    g.setIndex(new THREE.BufferAttribute(arrays.triangles, 1));
    g.computeVertexNormals();
    object = { geometry: g, kind: 'mesh' };
  } else {
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(arrays.points, 3));
    object = { geometry: g, kind: 'points' };
  }
  state.templates.set(header.name, object);
  drawPerceived();
}

function instanceObject(item) {
  const template = state.templates.get(item.name);
  const colour = new THREE.Color(item.colour);
  const group = new THREE.Group();
  if (template?.kind === 'mesh') {
    group.add(new THREE.Mesh(template.geometry, new THREE.MeshLambertMaterial({ color: colour })));
  } else if (template) {
    group.add(new THREE.Points(template.geometry, new THREE.PointsMaterial({ color: colour, size: 0.004 })));
  } else {
    const size = item.bbox_max.map((v, i) => v - item.bbox_min[i]);
    const box = new THREE.Mesh(new THREE.BoxGeometry(...size), new THREE.MeshLambertMaterial({ color: colour, transparent: true, opacity: 0.6 }));
    box.position.set(...item.bbox_max.map((v, i) => (v + item.bbox_min[i]) / 2));
    return box;  // a world-frame box until the template arrives
  }
  group.matrixAutoUpdate = false;
  group.matrix.copy(rowMajor(item.pose));
  return group;
}

function label(text, colour) {
  const div = document.createElement('div');
  div.className = 'label3d';
  div.style.borderLeft = `4px solid ${colour}`;
  div.textContent = text;
  return new CSS2DObject(div);
}

function drawPerceived() {
  for (const child of [...perceived.children]) {
    child.traverse((c) => { if (c instanceof CSS2DObject) c.element.remove(); });
    perceived.remove(child);
  }
  for (const child of [...markers.children]) {
    child.traverse((c) => { if (c instanceof CSS2DObject) c.element.remove(); });
    markers.remove(child);
  }
  for (const item of state.detections) {
    const object = instanceObject(item);
    object.userData.id = item.id;
    const centre = item.bbox_max.map((v, i) => (v + item.bbox_min[i]) / 2);
    const tag = label(item.id, item.colour);
    tag.position.set(centre[0], centre[1], item.bbox_max[2] + 0.03);
    const holder = new THREE.Group();
    holder.add(object);
    holder.add(tag);
    holder.userData.id = item.id;
    perceived.add(holder);
    // The left view outlines the instances, the chosen one brighter.
    const box = new THREE.Box3(new THREE.Vector3(...item.bbox_min), new THREE.Vector3(...item.bbox_max));
    const helper = new THREE.Box3Helper(box, new THREE.Color(item.colour));
    helper.material.linewidth = 1;
    helper.material.transparent = true;
    helper.material.opacity = item.id === state.chosen ? 1.0 : 0.45;
    markers.add(helper);
    if (item.id === state.chosen) {
      const t = label(item.id, item.colour);
      t.position.set(centre[0], centre[1], item.bbox_max[2] + 0.03);
      markers.add(t);
    }
  }
  $('perceived-count').textContent = state.detections.length
    ? `${state.detections.length} instance(s) as their templates at their detected poses`
    : 'no detections yet: press Initialization';
  followHeld();
  left.request();
  right.request();
}

function drawPickList() {
  const list = $('picklist');
  list.innerHTML = '';
  if (!state.detections.length) {
    list.innerHTML = '<li class="empty">none yet</li>';
    return;
  }
  for (const item of state.detections) {
    const li = document.createElement('li');
    li.dataset.id = item.id;
    li.className = item.id === state.chosen ? 'chosen' : '';
    li.innerHTML = `<span class="swatch" style="background:${item.colour}"></span><span class="name"></span><span class="score">fit ${item.fitness.toFixed(2)}</span>`;
    li.querySelector('.name').textContent = item.id;
    li.addEventListener('click', () => { state.chosen = item.id; drawPickList(); drawPerceived(); updateButtons(); });
    list.appendChild(li);
  }
}

// The instance the robot holds follows the gripper in the right view.
function followHeld() {
  const robot = state.lastRobot;
  if (!robot || !state.picked) return;
  const holder = perceived.children.find((c) => c.userData.id === state.picked);
  if (!holder) return;
  const worldFromTcp = rowMajor(robot.world_from_tcp);
  if (!robot.holding) {
    holder.matrixAutoUpdate = true;
    holder.position.set(0, 0, 0); holder.quaternion.identity(); holder.scale.set(1, 1, 1);
    holder.updateMatrix();
    return;
  }
  if (!state.holdingFrom) state.holdingFrom = worldFromTcp.clone().invert();
  holder.matrixAutoUpdate = false;
  holder.matrix.multiplyMatrices(worldFromTcp, state.holdingFrom);
  right.request();
}

// -- robot --------------------------------------------------------------------------------
const robotMaterial = new THREE.MeshLambertMaterial({ color: 0xb9c2cc });
const robotPromise = loadUrdf('/assets/robots/ur5e_robotiq_2f85.urdf', '/assets/robots/', robotMaterial).then(async (first) => {
  const second = await loadUrdf('/assets/robots/ur5e_robotiq_2f85.urdf', '/assets/robots/', robotMaterial);
  for (const [view, robot] of [[left, first], [right, second]]) {
    robot.root.matrixAutoUpdate = false;
    robot.root.visible = false;
    view.scene.add(robot.root);
    state.robots.push(robot);
  }
  if (state.lastRobot) onRobot(state.lastRobot);
}).catch((error) => logLine({ level: 'error', source: 'ui', text: `The robot model could not be loaded: ${error}` }));

function onRobot(message) {
  state.lastRobot = message;
  const values = {};
  message.names.forEach((name, i) => { values[name] = message.q[i]; });
  const width = Math.min(Math.max(message.gripper_width_m, 0), GRIPPER_MAX_WIDTH);
  values.robotiq_85_left_knuckle_joint = GRIPPER_MAX_ANGLE * (1 - width / GRIPPER_MAX_WIDTH);
  const mount = rowMajor(message.world_from_base);
  for (const robot of state.robots) {
    robot.setJoints(values);
    robot.root.matrix.copy(mount);
    robot.root.visible = true;
  }
  if (!message.holding) state.holdingFrom = null;
  followHeld();
  left.request();
  right.request();
}

// -- twin overlay (ground truth, off by default) ---------------------------------------------
const plyCache = new Map();
function onWorld(message) {
  state.world = message;
  const byName = new Map(twinGroup.children.map((c) => [c.name, c]));
  for (const body of message.bodies) {
    if (body.name.startsWith('wall') || body.name === 'ceiling' || body.name === 'floor') continue;
    let object = byName.get(body.name);
    if (!object) {
      const material = new THREE.MeshLambertMaterial({ color: new THREE.Color(...body.colour) });
      object = new THREE.Group();
      object.name = body.name;
      object.matrixAutoUpdate = false;
      if (body.box) {
        object.add(new THREE.Mesh(new THREE.BoxGeometry(...body.box), material));
      } else if (body.mesh) {
        if (!plyCache.has(body.mesh)) plyCache.set(body.mesh, new PLYLoader().loadAsync(`/assets/${body.mesh}`));
        plyCache.get(body.mesh).then((g) => { g.computeVertexNormals(); object.add(new THREE.Mesh(g, material)); left.request(); });
      }
      twinGroup.add(object);
    }
    object.matrix.copy(rowMajor(body.pose));
  }
  left.request();
}

// -- interaction in the left view -----------------------------------------------------------
const raycaster = new THREE.Raycaster();
raycaster.params.Points.threshold = 0.008;

function insideClip(p) {
  if (!$('cutaway').checked) return true;
  return p.x >= CLIP.min.x && p.x <= CLIP.max.x && p.y >= CLIP.min.y && p.y <= CLIP.max.y && p.z >= CLIP.min.z && p.z <= CLIP.max.z;
}

function pickSurface(clientX, clientY) {
  const rect = left.renderer.domElement.getBoundingClientRect();
  const ndc = new THREE.Vector2(((clientX - rect.left) / rect.width) * 2 - 1, -((clientY - rect.top) / rect.height) * 2 + 1);
  raycaster.setFromCamera(ndc, left.camera);
  const targets = [state.mesh?.visible ? state.mesh : null, state.cloud?.visible ? state.cloud : null].filter(Boolean);
  const hits = raycaster.intersectObjects(targets, false).filter((h) => insideClip(h.point));
  return hits.length ? hits[0].point : null;
}

function pointsInRectangle(x0, y0, x1, y1) {
  // The 3D box around the displayed points inside a screen rectangle, nearest surface only.
  if (!state.cloud) return null;
  const rect = left.renderer.domElement.getBoundingClientRect();
  const positions = state.cloud.geometry.attributes.position.array;
  const v = new THREE.Vector3();
  const inside = [];
  const lo = [Math.min(x0, x1), Math.min(y0, y1)], hi = [Math.max(x0, x1), Math.max(y0, y1)];
  for (let i = 0; i < positions.length; i += 3) {
    v.set(positions[i], positions[i + 1], positions[i + 2]);
    if (!insideClip(v)) continue;
    const depth = v.distanceTo(left.camera.position);
    v.project(left.camera);
    const sx = rect.left + (v.x + 1) / 2 * rect.width, sy = rect.top + (1 - v.y) / 2 * rect.height;
    if (v.z < 1 && sx >= lo[0] && sx <= hi[0] && sy >= lo[1] && sy <= hi[1]) inside.push([i, depth]);
  }
  if (inside.length < 10) return null;
  const depths = inside.map((e) => e[1]).sort((a, b) => a - b);
  const near = depths[Math.floor(depths.length * 0.05)] + 0.25;
  const min = [Infinity, Infinity, Infinity], max = [-Infinity, -Infinity, -Infinity];
  for (const [i, depth] of inside) {
    if (depth > near) continue;
    for (let k = 0; k < 3; k++) { min[k] = Math.min(min[k], positions[i + k]); max[k] = Math.max(max[k], positions[i + k]); }
  }
  return [min, max];
}

let press = null;
const canvas = left.renderer.domElement;
canvas.addEventListener('pointerdown', (e) => {
  press = { x: e.clientX, y: e.clientY, box: state.mode === 'select' && e.shiftKey && e.button === 0 };
  if (press.box) left.controls.enabled = false;
});
canvas.addEventListener('pointermove', (e) => {
  if (!press?.box) return;
  const host = $('view-left').getBoundingClientRect();
  const r = $('box-rect');
  r.hidden = false;
  r.style.left = `${Math.min(press.x, e.clientX) - host.left}px`;
  r.style.top = `${Math.min(press.y, e.clientY) - host.top}px`;
  r.style.width = `${Math.abs(e.clientX - press.x)}px`;
  r.style.height = `${Math.abs(e.clientY - press.y)}px`;
});
window.addEventListener('pointerup', (e) => {
  if (!press) return;
  const start = press;
  press = null;
  left.controls.enabled = true;
  $('box-rect').hidden = true;
  if (e.target !== canvas && !start.box) return;
  const moved = Math.hypot(e.clientX - start.x, e.clientY - start.y);
  if (start.box && moved > 6) {
    const box = pointsInRectangle(start.x, start.y, e.clientX, e.clientY);
    if (!box) { hint('No model points inside that box: try again.', 2500); return; }
    openSelectForm({ box });
    return;
  }
  if (moved > 5 || e.button !== 0) return;  // that was an orbit, not a click
  const point = pickSurface(e.clientX, e.clientY);
  if (!point) { hint('No model surface under the pointer.', 2000); return; }
  if (state.mode === 'select') {
    openSelectForm({ point: [point.x, point.y, point.z] });
  } else {
    setTarget([point.x, point.y, point.z]);
  }
});

function setTarget(p) {
  state.target = p;
  targetMarker.position.set(...p);
  targetMarker.visible = true;
  left.request();
  send({ cmd: 'target', point: p });
  $('st-target').textContent = p.map((v) => v.toFixed(3)).join(', ') + ' m';
  updateButtons();
}

let hintTimer = null;
function hint(text, ms) {
  const h = $('hint');
  h.textContent = text;
  h.hidden = !text;
  clearTimeout(hintTimer);
  if (ms) hintTimer = setTimeout(() => { h.hidden = state.mode !== 'select'; if (state.mode === 'select') h.textContent = SELECT_HINT; }, ms);
}
const SELECT_HINT = 'Select: click the object in the model, or Shift+drag a box around it (Esc cancels)';

function setMode(mode) {
  state.mode = mode;
  $('btn-select').classList.toggle('active', mode === 'select');
  hint(mode === 'select' ? SELECT_HINT : '');
}
window.addEventListener('keydown', (e) => { if (e.key === 'Escape') setMode('normal'); });

let selection = null;
function openSelectForm(where) {
  selection = where;
  $('select-where').textContent = where.point
    ? `Object at ${where.point.map((v) => v.toFixed(3)).join(', ')} m`
    : `Box from ${where.box[0].map((v) => v.toFixed(2)).join(', ')} to ${where.box[1].map((v) => v.toFixed(2)).join(', ')} m`;
  $('select-form').showModal();
}
$('select-form').addEventListener('close', () => {
  const form = $('select-form');
  if (form.returnValue === 'store' && selection) {
    send({ cmd: 'select', name: $('sel-name').value.trim(), material: $('sel-material').value.trim(), colour: $('sel-colour').value.trim(), ...selection });
    setMode('normal');
  }
  selection = null;
});

// -- buttons ----------------------------------------------------------------------------
$('btn-scan').addEventListener('click', () => send({ cmd: 'scan' }));
$('btn-initialize').addEventListener('click', () => send({ cmd: 'initialize' }));
$('btn-reconstruct').addEventListener('click', () => send({ cmd: 'reconstruct' }));
$('btn-select').addEventListener('click', () => setMode(state.mode === 'select' ? 'normal' : 'select'));
$('btn-pick').addEventListener('click', () => {
  if (!state.chosen) { hint('Choose an instance in the pick list first.', 2500); return; }
  state.picked = state.chosen;
  state.holdingFrom = null;
  send({ cmd: 'pick', instance_id: state.chosen });
});
$('btn-place').addEventListener('click', () => {
  if (!state.target) { hint('Click a surface in the model where the object goes, then press Place.', 3000); return; }
  send({ cmd: 'place', target: state.target });
});
$('btn-stop').addEventListener('click', () => send({ cmd: 'stop' }));

function updateButtons() {
  const busy = !!state.status?.task;
  const connected = state.ws?.readyState === WebSocket.OPEN;
  for (const id of ['btn-scan', 'btn-initialize', 'btn-reconstruct', 'btn-select', 'btn-pick', 'btn-place']) {
    $(id).disabled = busy || !connected;
  }
  $('btn-stop').disabled = false;  // always
}

// -- status -----------------------------------------------------------------------------
function onStatus(s) {
  state.status = s;
  const task = s.task;
  $('taskbar').classList.toggle('busy', !!task);
  const fill = $('task-fill');
  if (task) {
    $('task-text').textContent = `${task.text} · ${task.elapsed_s.toFixed(0)} s`;
    fill.classList.toggle('indeterminate', task.fraction === null);
    fill.style.width = task.fraction === null ? '' : `${Math.round(task.fraction * 100)}%`;
    $('st-task').textContent = task.name;
  } else {
    $('task-text').textContent = 'Idle: ready';
    fill.classList.remove('indeterminate');
    fill.style.width = '0';
    $('st-task').textContent = 'idle';
  }
  const f = s.fusion;
  $('st-fusion').textContent = f.frames ? `${f.rate_hz.toFixed(1)} frames/s · last frame ${f.ok ? 'fused' : 'rejected: ' + f.reason}` : 'no frames yet';
  $('st-registration').textContent = f.frames ? `fitness ${f.fitness.toFixed(2)} · RMSE ${f.rmse_mm.toFixed(1)} mm · ${f.path || '-'} · ${f.duration_ms} ms` : '-';
  const shown = state.cloudInfo ? state.cloudInfo.shown : 0;
  $('st-model').textContent = s.model.points
    ? `${s.model.points.toLocaleString()} points (${shown.toLocaleString()} shown)${s.model.mesh_triangles ? ` · mesh ${s.model.mesh_triangles.toLocaleString()} triangles` : ''}`
    : 'none: press Scan';
  const r = s.robot;
  $('st-robot').textContent = r ? `${r.mode}${r.moving && r.mode !== 'moving' ? ' (moving)' : ''} · safety ${r.safety.replace('_', ' ')}` : 'no state yet';
  $('st-gripper').textContent = r ? `${r.gripper_mm.toFixed(0)} mm open${r.holding ? ' · holding ' + r.holding : ''}` : '-';
  $('st-planner').textContent = s.planner;
  const services = $('services');
  services.innerHTML = '';
  for (const [name, h] of Object.entries(s.services)) {
    const chip = document.createElement('span');
    chip.className = `chip${h.alive ? ' up' : ''}`;
    chip.dataset.service = name;
    chip.textContent = `${name} ${h.alive ? 'up' : 'down'}`;
    chip.title = h.alive ? `${h.state}, up ${h.uptime_s ?? '?'} s` : 'no liveliness token on the bus';
    services.appendChild(chip);
  }
  updateButtons();
}

function logLine(entry) {
  const li = document.createElement('li');
  li.className = entry.level;
  const src = document.createElement('span');
  src.className = 'src';
  src.textContent = `${new Date((entry.time ?? Date.now() / 1000) * 1000).toLocaleTimeString()} ${entry.source}`;
  li.appendChild(src);
  li.appendChild(document.createTextNode(entry.text));
  const list = $('activity');
  list.insertBefore(li, list.firstChild);
  while (list.children.length > 200) list.removeChild(list.lastChild);
}

// -- connection -------------------------------------------------------------------------
function send(message) {
  if (state.ws?.readyState === WebSocket.OPEN) state.ws.send(JSON.stringify(message));
  else logLine({ level: 'error', source: 'ui', text: 'Not connected to the console: the command was not sent.' });
}

function connect() {
  const ws = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`);
  ws.binaryType = 'arraybuffer';
  state.ws = ws;
  ws.onopen = () => { $('connection').className = 'ok'; updateButtons(); };
  ws.onclose = () => {
    $('connection').className = '';
    $('connection').textContent = 'Connection to the console lost: reconnecting…';
    updateButtons();
    setTimeout(connect, 1000);
  };
  ws.onmessage = (event) => {
    if (typeof event.data !== 'string') {
      const { header, arrays } = unpack(event.data);
      if (header.type === 'cloud') onCloud(header, arrays);
      else if (header.type === 'mesh') onMesh(header, arrays);
      else if (header.type === 'template') onTemplate(header, arrays);
      return;
    }
    const m = JSON.parse(event.data);
    switch (m.type) {
      case 'hello': $('cell').textContent = `cell ${m.cell}`; state.palette = m.palette; break;
      case 'status': onStatus(m); break;
      case 'robot': if (state.robots.length) onRobot(m); else state.lastRobot = m; break;
      case 'world': onWorld(m); break;
      case 'detections':
        state.detections = m.items;
        if (!m.items.some((d) => d.id === state.chosen)) state.chosen = m.items.length ? m.items[0].id : null;
        drawPickList(); drawPerceived(); updateButtons(); break;
      case 'log': logLine(m); break;
      case 'mesh_clear':
        if (state.mesh) { modelGroup.remove(state.mesh); state.mesh = null; showModel(); }
        break;
      case 'picked': state.picked = m.id; break;
      case 'placed': state.picked = null; state.holdingFrom = null; drawPerceived(); break;
      default: break;
    }
  };
}

function loop(now) {
  for (const view of views) view.tick(now);
  requestAnimationFrame(loop);
}

// Point budget: the cloud arrives in a shuffled order, so any prefix is an even sample. While
// the camera moves, draw the prefix that holds about 30 frames/s; at rest, draw every point.
const budget = { points: Infinity, last: 0, idleTimer: null };
left.budget = (now) => {
  const cloud = state.cloud;
  if (!cloud) return;
  const total = cloud.geometry.attributes.position.count;
  const interacting = now - left.moving < 200 || left.continuous;
  if (interacting && budget.adaptive) {
    const dt = budget.last ? now - budget.last : 33;
    if (dt > 40) budget.points = Math.max(20000, Math.min(total, budget.points) * Math.max(0.5, 33 / dt));
    else if (dt < 28) budget.points = Math.min(total, budget.points * 1.15);
    cloud.geometry.setDrawRange(0, Math.floor(Math.min(total, budget.points)));
    clearTimeout(budget.idleTimer);
    budget.idleTimer = setTimeout(() => left.request(), 250);  // the full draw once it rests
  } else {
    cloud.geometry.setDrawRange(0, total);
  }
  budget.last = interacting ? now : 0;
};
budget.adaptive = true;
requestAnimationFrame(loop);
connect();
updateButtons();

// -- hooks for tests and benchmarks (no effect on the operator) ---------------------------
window.telepick = {
  state, views: { left, right }, robotReady: robotPromise,
  project(p) {
    const rect = left.renderer.domElement.getBoundingClientRect();
    const v = new THREE.Vector3(...p).project(left.camera);
    return { x: rect.left + (v.x + 1) / 2 * rect.width, y: rect.top + (1 - v.y) / 2 * rect.height };
  },
  async measureFps(seconds, adaptive = true) {
    // Orbit the left view continuously and count the frames drawn (adaptive: with the budget).
    const view = left;
    budget.adaptive = adaptive;
    budget.points = Infinity;
    view.continuous = true;
    const start = performance.now();
    const frames0 = view.frames;
    const target = view.controls.target.clone();
    const radius = view.camera.position.clone().sub(target);
    await new Promise((resolve) => {
      const step = () => {
        const t = (performance.now() - start) / 1000;
        const r = radius.clone().applyAxisAngle(new THREE.Vector3(0, 0, 1), t * 0.5);
        view.camera.position.copy(target).add(r);
        view.camera.lookAt(target);
        if (t < seconds) requestAnimationFrame(step); else resolve();
      };
      requestAnimationFrame(step);
    });
    view.continuous = false;
    budget.adaptive = true;
    const drawn = state.cloud ? state.cloud.geometry.drawRange.count : 0;
    view.request();
    return { fps: (view.frames - frames0) / ((performance.now() - start) / 1000), points_drawn: drawn };
  },
};
