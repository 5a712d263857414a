// The page's entry: one websocket to the view server. Text messages are JSON snapshots
// (about 10 a second), binary ones a new camera frame (a little-endian uint32 frame id,
// then PNG). Each snapshot redraws every panel once; nothing is drawn between them.

import { cameraInfo, drawCamera } from "./camera.js";
import { showDropped, showGame, showServices, showStatus, showTime } from "./panels.js";
import { drawPlot, linear, symlog } from "./plots.js";
import { drawTable, tableInfo } from "./table.js";

const RETRY_MS = 1000;
const el = (id) => document.getElementById(id);

// What the page holds, also read by the tests (window.aifView).
const view = { last: null, snapshots: 0, frames: 0, bitmap: null, bitmapId: null, socket: null };
window.aifView = view;

function draw(snap) {
  drawCamera(el("camera"), view.bitmap, snap);
  el("camera-info").textContent = cameraInfo(snap);
  drawTable(el("table"), snap);
  el("table-info").textContent = tableInfo(snap);
  const p = snap.plots;
  drawPlot(el("plot-f3"), p, [{ label: "F (level 3)", colour: "#ff9f1c", points: p ? p.f3 : [] }], symlog);
  drawPlot(el("plot-f4"), p, [{ label: "F (level 4)", colour: "#7cc4ff", points: p ? p.f4 : [] }], linear);
  drawPlot(el("plot-err"), p, [
    { label: "level 3", colour: "rgb(255, 60, 220)", points: p ? p.err3 : [] },
    { label: "level 4", colour: "#7cc4ff", points: p ? p.err4 : [] },
  ], linear, " m", 0);
  showGame(snap.game);
  showServices(snap.services, snap.mode);
  showTime(snap);
  showDropped(snap);
  showPlayback(snap.playback);
}

// --- recordings: play, pause, seek, speed ---

let dragging = false;

function showPlayback(p) {
  el("controls").hidden = !p;
  if (!p) return;
  const seek = el("seek");
  seek.min = p.start;
  seek.max = p.end;
  if (!dragging) seek.value = p.t;
  el("play").textContent = p.playing ? "❚❚ pause" : "▶ play";
  el("play").dataset.playing = String(p.playing);
  el("file").textContent = p.file || "";
}

function send(command) {
  if (view.socket && view.socket.readyState === WebSocket.OPEN) view.socket.send(JSON.stringify(command));
}

function togglePlay() {
  const playing = view.last && view.last.playback && view.last.playback.playing;
  send({ cmd: playing ? "pause" : "play" });
}

el("play").addEventListener("click", togglePlay);
el("seek").addEventListener("pointerdown", () => { dragging = true; });
el("seek").addEventListener("pointerup", () => { dragging = false; });
el("seek").addEventListener("input", (e) => send({ cmd: "seek", t: Number(e.target.value) }));
el("seek").addEventListener("change", (e) => {
  dragging = false;
  send({ cmd: "seek", t: Number(e.target.value) });
});
el("speed").addEventListener("change", (e) => send({ cmd: "speed", speed: Number(e.target.value) }));
document.addEventListener("keydown", (e) => {
  if (e.code === "Space" && view.last && view.last.playback && e.target.tagName !== "BUTTON") {
    e.preventDefault();
    togglePlay();
  }
});

// --- the connection ---

async function takeFrame(buffer) {
  const id = new DataView(buffer).getUint32(0, true);
  const bitmap = await createImageBitmap(new Blob([buffer.slice(4)], { type: "image/png" }));
  view.bitmap = bitmap;
  view.bitmapId = id;
  view.frames += 1;
  if (view.last) drawCamera(el("camera"), bitmap, view.last); // the snapshot may have come first
}

function connect() {
  const socket = new WebSocket(`ws://${location.host}/ws`);
  socket.binaryType = "arraybuffer";
  view.socket = socket;
  socket.addEventListener("open", () => showStatus("connected", true));
  socket.addEventListener("message", (event) => {
    if (typeof event.data === "string") {
      const snap = JSON.parse(event.data);
      view.last = snap;
      view.snapshots += 1;
      draw(snap);
    } else {
      takeFrame(event.data);
    }
  });
  socket.addEventListener("close", () => {
    showStatus("disconnected: retrying", false);
    setTimeout(connect, RETRY_MS);
  });
}

connect();
