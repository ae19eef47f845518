// homer teleop's page: sends TidyBot++'s `message` events from a WebXR phone, a keyboard, a mouse or a gamepad.
// Every source ends in the same three messages (see homer/clients/teleop/messages.py):
//   {timestamp, device_id, teleop_mode, position, orientation, gripper_delta} while a finger is down,
//   {timestamp, device_id} while none is, {timestamp, state_update} for the buttons.
import { SocketLink } from '/static/socket.js';

const deviceId = Math.random().toString(36).substring(2, 15);
const SEND_PERIOD_MS = 1000 / 30;
const LINGER_MS = 400; // the keyboard or gamepad stays "touching" this long after the last input
const LINEAR_SPEED_M_S = 0.2;
const ANGULAR_SPEED_RAD_S = 0.8;
const DEAD_ZONE = 0.15;
const MOUSE_M_PER_PX = 0.001; // a drag on the pad moves the virtual phone 1 mm per pixel
// The server moves a pose from the phone's camera to its centre by R(q) @ offset (robot axes);
// the desktop sources send their pose already shifted back, so their motion is exactly the keys'.
const DEVICE_CAMERA_OFFSET_M = [0.0, 0.02, -0.04];

// Round-trip times --------------------------------------------------------------------------------
const rtts = [];
let echoes = 0;
function onEcho(timestamp) {
  rtts.push(Date.now() - timestamp);
  if (rtts.length > 100) rtts.shift();
  echoes += 1;
  const mean = rtts.reduce((a, b) => a + b, 0) / rtts.length;
  const std = Math.sqrt(rtts.reduce((a, b) => a + (b - mean) ** 2, 0) / rtts.length);
  document.getElementById('rtt').innerText =
    `${Math.min(...rtts)}/${mean.toFixed(1)}/${Math.max(...rtts)}/${std.toFixed(1)} ms`;
}

function onStatus(status) {
  const recording = document.getElementById('recording');
  recording.innerText = status.recording
    ? `recording ${status.task}, seed ${status.seed}`
    : `not recording; episodes saved: ${status.episodes_recorded}, scene seed ${status.seed}`;
  recording.className = status.recording ? 'recording' : '';
}

const link = new SocketLink(
  (name, data) => {
    if (name === 'echo') onEcho(data);
    else if (name === 'status') onStatus(data);
  },
  (status) => { document.getElementById('status').innerText = status; },
);
let sent = 0;
function send(data) {
  if (link.send(data)) sent += 1;
}
function sendState(state) {
  send({ timestamp: Date.now(), state_update: state });
}
function sendIdle() {
  send({ timestamp: Date.now(), device_id: deviceId });
}
function sendPose(mode, position, orientation, gripperDelta) {
  const data = { timestamp: Date.now(), device_id: deviceId, teleop_mode: mode, position, orientation };
  if (mode === 'arm') data.gripper_delta = Math.max(-1, Math.min(1, gripperDelta));
  send(data);
}

// Quaternions, w x y z, robot axes (+x forward, +y left, +z up) --------------------------------------
function quatMultiply(a, b) {
  return [
    a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
    a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
    a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
    a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
  ];
}
function quatFromRotvec(v) {
  const angle = Math.hypot(v[0], v[1], v[2]);
  if (angle < 1e-12) return [1, 0, 0, 0];
  const s = Math.sin(angle / 2) / angle;
  return [Math.cos(angle / 2), v[0] * s, v[1] * s, v[2] * s];
}
function quatRotate(q, v) {
  const p = quatMultiply(quatMultiply(q, [0, ...v]), [q[0], -q[1], -q[2], -q[3]]);
  return [p[1], p[2], p[3]];
}

// A phone pose driven by keys or sticks: the centre and orientation in robot axes, sent in WebXR's
// axes (+x right, +y up, +z back): robot (x, y, z) = (-z, -x, y), so WebXR (x, y, z) = (-y, z, -x).
const virtualPhone = { position: [0, 0, 0], quat: [1, 0, 0, 0], mode: 'arm', gripperClosed: false,
  gripperAtTouch: 0, lastInputMs: -Infinity, touching: false };

function virtualMove(linear, angular, dtS) {
  for (let i = 0; i < 3; i += 1) virtualPhone.position[i] += linear[i] * LINEAR_SPEED_M_S * dtS;
  const dq = quatFromRotvec(angular.map((w) => w * ANGULAR_SPEED_RAD_S * dtS));
  virtualPhone.quat = quatMultiply(dq, virtualPhone.quat);
}

function sendVirtualPhone() {
  const touching = Date.now() - virtualPhone.lastInputMs < LINGER_MS;
  if (touching && !virtualPhone.touching) virtualPhone.gripperAtTouch = virtualPhone.gripperClosed ? 1 : 0;
  virtualPhone.touching = touching;
  document.getElementById('control').innerText = touching ? `${virtualPhone.mode} (engaged)` : 'idle';
  document.getElementById('control').className = touching ? 'engaged' : '';
  if (!touching) {
    sendIdle();
    return;
  }
  const offset = quatRotate(virtualPhone.quat, DEVICE_CAMERA_OFFSET_M);
  const camera = virtualPhone.position.map((p, i) => p - offset[i]);
  const [w, x, y, z] = virtualPhone.quat;
  sendPose(
    virtualPhone.mode,
    { x: -camera[1], y: camera[2], z: -camera[0] },
    { x: -y, y: z, z: -x, w },
    (virtualPhone.gripperClosed ? 1 : 0) - virtualPhone.gripperAtTouch,
  );
}

// Keyboard -----------------------------------------------------------------------------------------
const held = new Set();
const KEY_AXES = {
  w: [[1, 0, 0], [0, 0, 0]], s: [[-1, 0, 0], [0, 0, 0]],
  a: [[0, 1, 0], [0, 0, 0]], d: [[0, -1, 0], [0, 0, 0]],
  r: [[0, 0, 1], [0, 0, 0]], f: [[0, 0, -1], [0, 0, 0]],
  q: [[0, 0, 0], [-1, 0, 0]], e: [[0, 0, 0], [1, 0, 0]],
  arrowleft: [[0, 0, 0], [0, 0, 1]], arrowright: [[0, 0, 0], [0, 0, -1]],
  arrowup: [[0, 0, 0], [0, -1, 0]], arrowdown: [[0, 0, 0], [0, 1, 0]],
};
window.addEventListener('keydown', (event) => {
  const key = event.key.toLowerCase();
  if (key in KEY_AXES) {
    held.add(key);
    event.preventDefault();
  } else if (key === ' ' && !event.repeat) {
    virtualPhone.gripperClosed = !virtualPhone.gripperClosed;
    event.preventDefault();
  } else if (key === 'b' && !event.repeat) {
    virtualPhone.mode = virtualPhone.mode === 'arm' ? 'base' : 'arm';
  } else {
    return;
  }
  virtualPhone.lastInputMs = Date.now();
});
window.addEventListener('keyup', (event) => { held.delete(event.key.toLowerCase()); });
window.addEventListener('blur', () => held.clear());

function keyboardInput(dtS) {
  if (held.size === 0) return;
  const linear = [0, 0, 0]; const angular = [0, 0, 0];
  for (const key of held) {
    for (let i = 0; i < 3; i += 1) { linear[i] += KEY_AXES[key][0][i]; angular[i] += KEY_AXES[key][1][i]; }
  }
  virtualMove(linear, angular, dtS);
  virtualPhone.lastInputMs = Date.now();
}

// Mouse: dragging on the pad moves the virtual phone (up = forward, sideways = sideways; with Shift,
// up = up), the wheel over it turns it; engaged while the button is down. ----------------------
const pad = document.getElementById('pad');
let drag = null;
pad.addEventListener('mousedown', (event) => {
  drag = { x: event.clientX, y: event.clientY };
  virtualPhone.lastInputMs = Date.now();
  event.preventDefault();
});
window.addEventListener('mouseup', () => { drag = null; });
window.addEventListener('mousemove', (event) => {
  if (!drag) return;
  const dx = (event.clientX - drag.x) * MOUSE_M_PER_PX; const dy = (event.clientY - drag.y) * MOUSE_M_PER_PX;
  drag = { x: event.clientX, y: event.clientY };
  virtualPhone.position[event.shiftKey ? 2 : 0] -= dy;
  virtualPhone.position[1] -= dx;
  virtualPhone.lastInputMs = Date.now();
});
pad.addEventListener('wheel', (event) => {
  virtualMove([0, 0, 0], [0, 0, -Math.sign(event.deltaY)], 0.05);
  virtualPhone.lastInputMs = Date.now();
  event.preventDefault();
}, { passive: false });

// Gamepad (the browser's Gamepad API, standard mapping) ------------------------------------------
const padPressed = {};
function gamepadInput(dtS) {
  for (const pad of navigator.getGamepads ? navigator.getGamepads() : []) {
    if (!pad) continue;
    const axis = (i) => (Math.abs(pad.axes[i] || 0) > DEAD_ZONE ? pad.axes[i] : 0);
    const button = (i) => Boolean(pad.buttons[i] && pad.buttons[i].pressed);
    const edge = (i) => { const now = button(i); const was = padPressed[`${pad.index}:${i}`]; padPressed[`${pad.index}:${i}`] = now; return now && !was; };
    const linear = [-axis(1), -axis(0), -axis(3)];
    const angular = [(button(5) ? 1 : 0) - (button(4) ? 1 : 0), (button(13) ? 1 : 0) - (button(12) ? 1 : 0), -axis(2)];
    if (edge(0)) virtualPhone.gripperClosed = !virtualPhone.gripperClosed;
    if (edge(3)) virtualPhone.mode = virtualPhone.mode === 'arm' ? 'base' : 'arm';
    if ([...linear, ...angular].some((v) => v !== 0) || pad.buttons.some((b) => b.pressed)) {
      virtualMove(linear, angular, dtS);
      virtualPhone.lastInputMs = Date.now();
    }
  }
}

// WebXR (a phone): TidyBot++'s immersive-ar session, the viewer pose's inverse sent every frame ------
let xrSession = null; let xrRefSpace = null; let gl = null;
let touchId; let touchStartY = 0; let touchDeltaY = 0; let touchMode = 'arm';

function onTouch(touch) {
  touchDeltaY = Math.max(-1, Math.min(1, (touchStartY - touch.clientY) / (0.2 * window.innerHeight)));
}
document.addEventListener('touchstart', (event) => {
  if (!xrSession || touchId !== undefined || event.target.closest('button')) return;
  const touch = event.changedTouches[0];
  touchId = touch.identifier; touchStartY = touch.clientY;
  touchMode = touch.clientX < 0.9 * window.innerWidth ? 'arm' : 'base';
  onTouch(touch);
});
document.addEventListener('touchmove', (event) => {
  for (const touch of event.changedTouches) if (touch.identifier === touchId) onTouch(touch);
});
const liftTouch = (event) => {
  for (const touch of event.changedTouches) if (touch.identifier === touchId) touchId = undefined;
};
document.addEventListener('touchend', liftTouch);
document.addEventListener('touchcancel', liftTouch);

function onXRFrame(_time, frame) {
  frame.session.requestAnimationFrame(onXRFrame);
  const arm = touchId !== undefined && touchMode === 'arm';
  gl.clearColor(touchId !== undefined && touchMode === 'base' ? 0.25 : 0, 0, arm ? 0.25 + 0.25 * touchDeltaY : 0, 0.5);
  gl.clear(gl.COLOR_BUFFER_BIT);
  const pose = touchId !== undefined ? frame.getViewerPose(xrRefSpace) : null;
  if (!pose) {
    sendIdle();
    return;
  }
  const { position: p, orientation: q } = pose.transform.inverse;
  sendPose(touchMode, { x: p.x, y: p.y, z: p.z }, { x: q.x, y: q.y, z: q.z, w: q.w }, touchDeltaY);
}

async function startXR() {
  const session = await navigator.xr.requestSession('immersive-ar', {
    optionalFeatures: ['dom-overlay'], domOverlay: { root: document.getElementById('overlay') },
  });
  xrSession = session;
  session.addEventListener('end', () => { xrSession = null; gl = null; touchId = undefined; });
  gl = document.createElement('canvas').getContext('webgl', { xrCompatible: true });
  session.updateRenderState({ baseLayer: new XRWebGLLayer(session, gl) });
  xrRefSpace = await session.requestReferenceSpace('local');
  session.requestAnimationFrame(onXRFrame);
  sendState('episode_started');
}

const xrButton = document.getElementById('xr');
if (navigator.xr) {
  navigator.xr.isSessionSupported('immersive-ar').then((supported) => {
    xrButton.disabled = !supported;
    xrButton.innerText = supported ? 'Start episode (AR)' : 'AR not available';
  });
}
xrButton.addEventListener('click', () => { startXR().catch((err) => { document.getElementById('status').innerText = `AR: ${err}`; }); });
document.getElementById('start').addEventListener('click', () => sendState('episode_started'));
document.getElementById('end').addEventListener('click', () => sendState('episode_ended'));
document.getElementById('reset').addEventListener('click', () => {
  if (xrSession) xrSession.end();
  sendState('reset_env');
});

// The desktop sources send at 30 Hz while no AR session runs (the session sends every XR frame).
let lastTickMs = Date.now();
setInterval(() => {
  const now = Date.now(); const dtS = Math.min(0.1, (now - lastTickMs) / 1000); lastTickMs = now;
  if (xrSession) return;
  keyboardInput(dtS);
  gamepadInput(dtS);
  if (drag) virtualPhone.lastInputMs = now; // a held button keeps the virtual finger down
  sendVirtualPhone();
}, SEND_PERIOD_MS);

// For tests and scripts: the same message path as the sources above.
window.homerTeleop = {
  deviceId, sendPose, sendIdle, sendState,
  // the keyboard's, mouse's and gamepad's phone centre (robot axes, m): how far they asked the robot to move
  stats: () => ({ sent, echoes, rtts: [...rtts], keyboardPosition: [...virtualPhone.position] }),
};
