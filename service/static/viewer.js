// UniAD viewer: polls the service, shows the chosen stream's latest BEV rendering and cameras.
// Images are fetched with fetch() (so the X-API-Key header can be sent) and shown as blob URLs.
"use strict";

// Laid out as the car sees it: front row left-to-right, then the back row.
const CAMERA_GRID = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT",
                     "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"];
const POLL_MS = 500;
const params = new URLSearchParams(window.location.search);
const sel = document.getElementById("stream");
const keyInput = document.getElementById("apikey");
const statusEl = document.getElementById("status");
const bev = document.getElementById("bev");
const cams = document.getElementById("cams");
let shownVersion = null;
let shownStream = null;

// The API key comes only from what the user types (never from the URL, where it would end up in
// history, logs and Referer headers); it is kept for this tab only and sent as a header.
keyInput.value = sessionStorage.getItem("uniad-api-key") || "";
keyInput.addEventListener("change", () => {
  sessionStorage.setItem("uniad-api-key", keyInput.value);
  shownVersion = null;
});

for (const cam of CAMERA_GRID) {
  const fig = document.createElement("figure");
  const img = document.createElement("img");
  img.id = "cam-" + cam;
  img.alt = cam;
  const cap = document.createElement("figcaption");
  cap.textContent = cam;
  fig.append(img, cap);
  cams.append(fig);
}

function headers() {
  return keyInput.value ? { "X-API-Key": keyInput.value } : {};
}

async function getJson(url) {
  const r = await fetch(url, { headers: headers(), cache: "no-store" });
  const body = await r.json();
  if (!r.ok) throw new Error(body.error ? body.error.code + ": " + body.error.message : r.status);
  return body;
}

async function setImage(img, url) {
  const r = await fetch(url, { headers: headers(), cache: "no-store" });
  if (!r.ok) return false;
  const blob = await r.blob();
  const old = img.src;
  img.src = URL.createObjectURL(blob);
  if (old.startsWith("blob:")) URL.revokeObjectURL(old);
  return true;
}

async function refreshStreams() {
  const { streams } = await getJson("/v1/streams");
  const wanted = sel.value || params.get("stream") || "";
  const ids = streams.map((s) => s.stream_id);
  if (ids.join("\n") !== Array.from(sel.options).map((o) => o.value).join("\n")) {
    sel.replaceChildren(...(ids.length ? ids : [""]).map((id) => {
      const o = document.createElement("option");
      o.value = id;
      o.textContent = id || "(no streams yet)";
      return o;
    }));
  }
  if (ids.includes(wanted)) sel.value = wanted;
  return streams;
}

async function tick() {
  try {
    const streams = await refreshStreams();
    const id = sel.value;
    const s = streams.find((x) => x.stream_id === id);
    if (!s) {
      statusEl.textContent = streams.length ? "pick a stream" : "no streams registered yet";
      return;
    }
    statusEl.textContent = `${id}: ${s.frames_processed} frames, ${s.live_tracks} live tracks, ` +
      `last t=${s.last_timestamp ?? "-"}`;
    const base = "/v1/streams/" + encodeURIComponent(id);
    const version = `${id}#${s.frames_processed}#${s.last_timestamp}`;
    if (version === shownVersion && id === shownStream) return;
    if (await setImage(bev, base + "/bev.png")) {
      bev.dataset.version = version;
      bev.dataset.frames = String(s.frames_processed);
    }
    if (s.frames_processed > 0) {
      await Promise.all(CAMERA_GRID.map((cam) =>
        setImage(document.getElementById("cam-" + cam), base + "/cameras/" + cam)));
    }
    shownVersion = version;
    shownStream = id;
    document.body.dataset.rendered = String(s.frames_processed);
  } catch (e) {
    statusEl.textContent = "error: " + e.message;
  } finally {
    setTimeout(tick, POLL_MS);
  }
}

sel.addEventListener("change", () => { shownVersion = null; });
tick();
