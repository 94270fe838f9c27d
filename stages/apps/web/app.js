// The page of `gloss serve`: a session's mesh with its current texture, face selection by
// painting, a rectangle or a lasso on a view image for a reference, and the session's operations
// over its
// WebSocket. three.js comes from npm (make setup).
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

// The address's fragment may carry the token and a session to open: #token=...&session=ID
const fragment = new URLSearchParams(location.hash.slice(1));
const token = fragment.get("token");
const $ = (id) => document.getElementById(id);
const withToken = (url) => (token ? `${url}${url.includes("?") ? "&" : "?"}token=${token}` : url);

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  if (token) headers.Authorization = `Bearer ${token}`;
  const reply = await fetch(path, { method, headers, body: body && JSON.stringify(body) });
  const data = await reply.json();
  if (!reply.ok) throw new Error(data.error || reply.statusText);
  return data;
}

function status(line) {
  const box = $("status");
  box.textContent = `${line}\n${box.textContent}`.slice(0, 4000);
}

// --- the scene --------------------------------------------------------------------------------
const view = $("view");
const renderer = new THREE.WebGLRenderer({ antialias: true });
renderer.setPixelRatio(window.devicePixelRatio);
view.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x202020);
scene.add(new THREE.AmbientLight(0xffffff, 1.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(1, 2, 3);
scene.add(sun);
const camera = new THREE.PerspectiveCamera(40, 1, 0.01, 100);
camera.position.set(0, 0.4, 2.2);
const controls = new OrbitControls(camera, renderer.domElement);
const raycaster = new THREE.Raycaster();

function resize() {
  renderer.setSize(view.clientWidth, view.clientHeight);
  camera.aspect = view.clientWidth / view.clientHeight;
  camera.updateProjectionMatrix();
  redraw();
}
// Drawn only when something changed (a continuous loop would keep a CPU busy drawing the same
// picture, which is what a software WebGL does in a headless browser).
let pending = false;
function redraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => { pending = false; renderer.render(scene, camera); });
}
controls.addEventListener("change", redraw);
window.addEventListener("resize", resize);
resize();

let hasTexture = false;  // the session has a texture (its state says so)
let sid = null, ws = null, mesh = null, overlay = null, centroids = null, positions = null;
let faces = null, meshName = "mesh";
const selected = new Set();

async function loadMesh() {
  const data = await api("GET", `/api/sessions/${sid}/mesh.json`);
  positions = new Float32Array(data.vertices.flat());
  faces = new Uint32Array(data.faces.flat());
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
  geometry.setAttribute("uv", new THREE.BufferAttribute(new Float32Array(data.uv.flat()), 2));
  geometry.setIndex(new THREE.BufferAttribute(faces, 1));
  geometry.computeVertexNormals();
  centroids = new Float32Array(faces.length);
  for (let f = 0; f < faces.length; f += 3)
    for (let k = 0; k < 3; k++)
      centroids[f + k] = (positions[3 * faces[f] + k] + positions[3 * faces[f + 1] + k] +
                          positions[3 * faces[f + 2] + k]) / 3;
  if (mesh) scene.remove(mesh, overlay);
  mesh = new THREE.Mesh(geometry, new THREE.MeshLambertMaterial({ color: 0x888888 }));
  overlay = new THREE.Mesh(new THREE.BufferGeometry(), new THREE.MeshBasicMaterial({
    color: 0xff3030, transparent: true, opacity: 0.45, polygonOffset: true,
    polygonOffsetFactor: -2, depthWrite: false }));
  scene.add(mesh, overlay);
  selected.clear();
  showSelection();
  await loadTexture();
  await loadViews();
  document.body.dataset.loaded = sid;  // the mesh and its texture are shown (tests wait for it)
}

async function bitmap(name) {
  const reply = await fetch(withToken(`/api/sessions/${sid}/${name}?t=${Date.now()}`));
  if (!reply.ok) return null;
  // flipped: UV v = 0 is the bottom row of the image
  return createImageBitmap(await reply.blob(), { imageOrientation: "flipY" });
}

function pixelsOf(image) {
  const canvas = document.createElement("canvas");
  canvas.width = image.width;
  canvas.height = image.height;
  const context = canvas.getContext("2d", { willReadFrequently: true });
  context.drawImage(image, 0, 0);
  return [canvas, context, context.getImageData(0, 0, image.width, image.height)];
}

async function loadTexture() {
  const [albedo, alpha] = hasTexture
    ? await Promise.all([bitmap("texture.png"), bitmap("alpha.png")]) : [null, null];
  if (!albedo) {  // no texture yet: plain grey
    mesh.material = new THREE.MeshLambertMaterial({ color: 0x888888 });
    return redraw();
  }
  const [canvas, context, pixels] = pixelsOf(albedo);
  if (alpha) {  // texels no run has reached are shown grey, not black
    const reached = pixelsOf(alpha)[2].data;
    for (let i = 0; i < reached.length; i += 4)
      if (reached[i] < 128) pixels.data.fill(136, i, i + 3);
    context.putImageData(pixels, 0, 0);
  }
  const texture = new THREE.CanvasTexture(canvas);
  texture.flipY = false;
  texture.colorSpace = THREE.SRGBColorSpace;
  mesh.material = new THREE.MeshLambertMaterial({ map: texture });
  redraw();
}

function showSelection() {
  const chosen = new Float32Array(selected.size * 9);
  let i = 0;
  for (const f of selected) {
    for (let k = 0; k < 3; k++) {
      const v = faces[3 * f + k];
      chosen.set(positions.subarray(3 * v, 3 * v + 3), 9 * i + 3 * k);
    }
    i++;
  }
  overlay.geometry.dispose();
  overlay.geometry = new THREE.BufferGeometry();
  overlay.geometry.setAttribute("position", new THREE.BufferAttribute(chosen, 3));
  $("count").textContent = selected.size;
  redraw();
}

let painting = 0;  // +1 select, -1 unselect
renderer.domElement.addEventListener("pointerdown", (e) => {
  if (!mesh || !(e.shiftKey || e.ctrlKey || e.metaKey)) return;
  painting = e.shiftKey ? 1 : -1;
  controls.enabled = false;
  paint(e);
});
renderer.domElement.addEventListener("pointermove", (e) => painting && paint(e));
window.addEventListener("pointerup", () => { painting = 0; controls.enabled = true; });

function paint(e) {
  const box = renderer.domElement.getBoundingClientRect();
  const pointer = new THREE.Vector2(((e.clientX - box.left) / box.width) * 2 - 1,
                                    -((e.clientY - box.top) / box.height) * 2 + 1);
  raycaster.setFromCamera(pointer, camera);
  const hit = raycaster.intersectObject(mesh)[0];
  if (!hit) return;
  const r2 = Number($("radius").value) ** 2;
  for (let f = 0; f < faces.length / 3; f++) {
    const dx = centroids[3 * f] - hit.point.x, dy = centroids[3 * f + 1] - hit.point.y,
          dz = centroids[3 * f + 2] - hit.point.z;
    if (dx * dx + dy * dy + dz * dz < r2 || f === hit.faceIndex)
      painting > 0 ? selected.add(f) : selected.delete(f);
  }
  showSelection();
}

// --- a reference from a region of a view image: a rectangle or a lasso -----------------------
const MAX_LASSO = 4096;  // points of a lasso the server takes: a longer outline is thinned
// {rect: [x0, y0, x1, y1]} or {lasso: [[x, y], ...]} in pixels of the view image, as the brush
// request takes them; null before a drag
let region = null;
let dragFrom = null;  // where a drag started, in pixels of the image

async function loadViews() {
  let views = [];
  try {
    ({ views } = await api("GET", `/api/sessions/${sid}/views`));
  } catch (e) {
    status(`no region on a view: ${e.message}`);
  }
  $("viewpanel").style.display = views.length ? "" : "none";
  $("views").innerHTML = views.map(
    (v) => `<option value="${v.id}">${v.id} (${v.width} x ${v.height})</option>`).join("");
  if (views.length) showView();
}

function showView() {
  const image = $("viewimage"), view = $("views").value;
  setRegion(null);
  image.onload = () => {
    $("viewregion").width = image.clientWidth;
    $("viewregion").height = image.clientHeight;
    drawRegion();
    document.body.dataset.view = view;  // the image is shown (tests wait for it)
  };
  image.src = withToken(`/api/sessions/${sid}/views/${view}/image.png`);
}

function imagePixel(e) {  // the pointer in pixels of the image, inside it
  const image = $("viewimage"), scale = image.naturalWidth / image.clientWidth;
  const box = $("viewregion").getBoundingClientRect();
  return [Math.min(Math.max((e.clientX - box.left) * scale, 0), image.naturalWidth),
          Math.min(Math.max((e.clientY - box.top) * scale, 0), image.naturalHeight)];
}

function setRegion(value) {
  region = value;
  $("region").textContent = !region ? "no region"
    : region.rect ? `${region.rect.map(Math.round).join(", ")} (x0, y0, x1, y1)`
    : `lasso of ${region.lasso.length} points`;
}

function drawRegion() {  // filled by the even-odd rule, as the server picks the lasso's pixels
  const canvas = $("viewregion"), context = canvas.getContext("2d");
  context.clearRect(0, 0, canvas.width, canvas.height);
  if (!region) return;
  const scale = canvas.width / $("viewimage").naturalWidth;
  context.beginPath();
  if (region.rect) {
    const [x0, y0, x1, y1] = region.rect.map((v) => v * scale);
    context.rect(x0, y0, x1 - x0, y1 - y0);
  } else {
    region.lasso.forEach(([x, y], i) => context[i ? "lineTo" : "moveTo"](x * scale, y * scale));
    context.closePath();
  }
  context.fillStyle = "rgba(255, 48, 48, 0.25)";
  context.strokeStyle = "#ff3030";
  context.lineWidth = 2;
  context.fill("evenodd");
  context.stroke();
}

$("viewregion").addEventListener("pointerdown", (e) => {
  dragFrom = imagePixel(e);
  if ($("regionmode").value === "lasso") setRegion({ lasso: [dragFrom] });
  $("viewregion").setPointerCapture(e.pointerId);
});
$("viewregion").addEventListener("pointermove", (e) => {
  if (!dragFrom) return;
  const [x, y] = imagePixel(e), [x0, y0] = dragFrom;
  if (region && region.lasso) {  // a point a pixel of the image or more from the last one
    const [px, py] = region.lasso[region.lasso.length - 1];
    if (Math.hypot(x - px, y - py) < 1) return;
    const lasso = [...region.lasso, [x, y]];
    setRegion({ lasso: lasso.length > MAX_LASSO ? lasso.filter((_, i) => i % 2 === 0) : lasso });
  } else {
    setRegion({ rect: [Math.min(x, x0), Math.min(y, y0), Math.max(x, x0), Math.max(y, y0)] });
  }
  drawRegion();
});
$("viewregion").addEventListener("pointerup", () => {
  dragFrom = null;
  if (region && region.lasso && region.lasso.length < 3) {
    setRegion(null);
    drawRegion();
    status("a lasso needs 3 points or more: drag a longer outline");
  }
});
$("views").onchange = showView;
$("regionmode").onchange = () => { setRegion(null); drawRegion(); };

// --- the session --------------------------------------------------------------------------------
function connect() {
  if (ws) ws.close();
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  ws = new WebSocket(withToken(`${scheme}://${location.host}/api/sessions/${sid}/events`));
  ws.onmessage = async (message) => {
    const event = JSON.parse(message.data);
    if (event.type === "progress") {
      status(`${event.kind}: ${event.desc} ${event.done}/${event.total}`);
    } else if (event.type === "error") {
      status(`error: ${event.error}`);
    } else if (event.type !== "pong") {
      status(`${event.kind || ""} ${event.type}${event.error ? `: ${event.error}` : ""}`);
    }
    // the state: in the first message, and in the result of each finished operation
    const state = event.type === "state" ? event : event.result;
    if (state && typeof state.session === "object") showState(state.session);
    if (event.type === "done" && event.kind === "open") await loadMesh();
    if (event.type === "done" && ["fill", "undo", "redo"].includes(event.kind)) {
      await loadTexture();
      if (event.kind === "fill") { selected.clear(); showSelection(); }
    }
    if (event.type === "done" && event.kind === "brush") {
      selected.clear();
      showSelection();
      setRegion(null);
      drawRegion();
    }
    if (event.type === "done" && event.kind === "export") {
      const name = `${meshName}.glb`;
      const url = withToken(`/api/sessions/${sid}/exports/${event.result.export}/${name}`);
      $("download").innerHTML = `<a href="${url}" download="${name}">download</a>`;
    }
    if (event.type === "done" && event.kind === "brush") $("brush").value = event.result.brush;
  };
}

function showState(session) {
  hasTexture = session.texture;
  const listed = [...$("sessions").options].find((o) => o.value === session.id);
  if (listed) listed.textContent = sessionLabel(session);
  $("undo").disabled = !session.can_undo;
  $("redo").disabled = !session.can_redo;
  const brush = $("brush"), current = brush.value;
  brush.innerHTML = '<option value="">the DAG\'s</option>' +
    session.brushes.map((b) => `<option>${b}</option>`).join("");
  brush.value = current;
}

async function open(id) {
  sid = id;
  const state = await api("GET", `/api/sessions/${sid}`);
  meshName = state.session.mesh;
  showState(state.session);
  connect();
  if (state.session.opened) await loadMesh();
  else status("opening the session (its DAG's runs)...");
}

const send = (message) => ws && ws.send(JSON.stringify(message));
$("fill").onclick = () => {
  if (!selected.size) return status("select faces first (shift + drag)");
  let params;
  try {
    params = JSON.parse($("params").value || "{}");
  } catch (e) {
    return status(`fill parameters are not JSON: ${e.message}`);
  }
  send({ type: "fill", faces: [...selected], brush: $("brush").value || null, params });
};
$("reference").onclick = () => {
  if (!selected.size) return status("select the reference faces first");
  send({ type: "brush", name: $("refname").value, faces: [...selected],
         source: $("refsource").value });
};
$("regionref").onclick = () => {
  if (!region) return status("drag a rectangle or a lasso on the view image first");
  send({ type: "brush", name: $("refname").value, view: $("views").value, ...region });
};
$("undo").onclick = () => send({ type: "undo" });
$("redo").onclick = () => send({ type: "redo" });
$("cancel").onclick = () => send({ type: "cancel" });
$("export").onclick = () => send({ type: "export", formats: ["glb"] });
$("clear").onclick = () => { selected.clear(); showSelection(); };
$("sessions").onchange = (e) => e.target.value && open(e.target.value);
$("new").onclick = async () => {
  const created = await api("POST", "/api/sessions", { mesh: $("meshes").value });
  await listSessions(created.session.id);
  await open(created.session.id);
};

$("upload").onclick = async () => {
  const file = $("file").files[0];
  if (!file) return status("choose a mesh file first (.obj, .ply, .stl, .off, .glb)");
  status(`uploading ${file.name} (${Math.round(file.size / 1024)} KB) and checking it...`);
  const reply = await fetch(withToken(`/api/uploads?name=${encodeURIComponent(file.name)}`),
                            { method: "POST", body: file });
  const upload = await reply.json();
  if (!reply.ok) return status(`error: ${upload.error}`);
  const created = await api("POST", "/api/sessions", { upload: upload.upload });
  await listSessions(created.session.id);
  await open(created.session.id);
};

async function listSessions(chosen) {
  const { sessions } = await api("GET", "/api/sessions");
  $("sessions").innerHTML = '<option value="">(pick a session)</option>' + sessions.map(
    (s) => `<option value="${s.id}">${sessionLabel(s)}</option>`).join("");
  if (chosen) $("sessions").value = chosen;
}

// a session in the list: its mesh, id and place in its history (steps done / steps)
const sessionLabel = (s) => `${s.mesh} ${s.id.slice(0, 8)} (${s.cursor}/${s.steps})`;

(async () => {
  const { meshes } = await api("GET", "/api/meshes");
  $("meshes").innerHTML = meshes.map((m) => `<option>${m}</option>`).join("");
  const wanted = fragment.get("session");
  await listSessions(wanted);
  if (wanted) await open(wanted);
})().catch((e) => status(`error: ${e.message}`));
