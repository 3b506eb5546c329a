// DrivePI Serve viewer: plain JS against the /v1 API (no build step, nothing loaded from elsewhere).
// Images are fetched with fetch() rather than <img src>, so the API key header travels with them.
"use strict";

const KEY_STORAGE = "drivepi-api-key";  // per tab (sessionStorage): a key should not outlive the session
const CAMERA_ORDER = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"];

const $ = (id) => document.getElementById(id);
const state = {
  key: sessionStorage.getItem(KEY_STORAGE) || "",
  sceneId: null,
  cameraUrls: [],         // object URLs of the shown images, revoked when replaced
  bevUrl: null,
  bevRequest: null,       // AbortController of the BEV being fetched
  answerRequest: null,    // AbortController of the answer being streamed
};

class ApiError extends Error {
  constructor(status, type, message) {
    super(message);
    this.status = status;
    this.type = type;
  }
}

// ------------------------------------------------------------------------------------------ API

async function api(path, options = {}) {
  const headers = { ...(options.headers || {}) };
  if (state.key) headers.Authorization = `Bearer ${state.key}`;
  const response = await fetch(path, { ...options, headers });
  if (!response.ok) throw await errorOf(response);
  return response;
}

async function errorOf(response) {
  let type = `http_${response.status}`;
  let message = response.statusText || "request failed";
  try {
    const body = await response.json();
    if (body && body.error) ({ type, message } = body.error);
  } catch (_) { /* not the JSON error model (a proxy's page, say): keep the status line */ }
  if (response.status === 401) askForKey();
  return new ApiError(response.status, type, message);
}

async function blobUrl(path, signal) {
  const response = await api(path, { signal });
  return URL.createObjectURL(await response.blob());
}

// ------------------------------------------------------------------------------------------ errors

function showError(error) {
  if (error.name === "AbortError") return;
  const title = error instanceof ApiError ? `${error.status} ${error.type}` : "error";
  $("error-title").textContent = title;
  // API messages start with the field ("z_min: …"); show it so the user sees what to fix.
  $("error-message").textContent = error.message;
  $("error").hidden = false;
}

function clearError() {
  $("error").hidden = true;
}

function askForKey() {
  $("key-form").hidden = false;
  $("key-input").focus();
}

// ------------------------------------------------------------------------------------------ model card

async function loadModelCard() {
  try {
    const card = (await (await api("/v1/models")).json()).data[0];
    const trained = card.trained ? "trained" : "untrained: answers are well-formed, not meaningful";
    $("model-card").textContent = `${card.id} on ${card.device} (${card.dtype}), ${trained}`;
    $("key-form").hidden = true;
  } catch (error) {
    $("model-card").textContent = error.status === 401 ? "API key needed" : "server not ready";
    if (error.status !== 401 || state.key) showError(error);  // a 401 with a key: the key is wrong
  }
}

// ------------------------------------------------------------------------------------------ scenes

async function generateScene(event) {
  event.preventDefault();
  const seed = Number($("seed-input").value);
  await withButton($("generate-button"), async () => {
    const response = await api("/v1/world/scenes", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ seed: $("seed-input").value === "" ? null : seed }),
    });
    await showScene(await response.json(), `seed ${seed}`);
  });
}

async function uploadScene() {
  const file = $("scene-file").files[0];
  if (!file) return;
  clearError();
  $("scene-info").textContent = `uploading ${file.name}…`;
  try {
    const response = await api("/v1/scenes", {
      method: "POST", headers: { "Content-Type": "application/msgpack" }, body: file,
    });
    await showScene(await response.json(), file.name);
  } catch (error) {
    $("scene-info").textContent = "upload failed";
    showError(error);
  } finally {
    $("scene-file").value = "";
  }
}

async function showScene(status, origin) {
  state.sceneId = status.scene_id;
  $("scene-info").textContent =
    `scene ${status.scene_id} (${origin}): ${status.num_points} LiDAR points, ${status.num_cameras} cameras`;
  $("transcript").replaceChildren();
  await Promise.all([showCameras(status), loadBev()]);
}

async function showCameras(status) {
  const names = [...CAMERA_ORDER.filter((n) => status.cameras.includes(n)),
                 ...status.cameras.filter((n) => !CAMERA_ORDER.includes(n))];
  const box = $("cameras");
  if (!names.length) {
    box.innerHTML = '<p class="muted">This scene has no cameras (LiDAR only).</p>';
    return;
  }
  box.replaceChildren(...names.map((name) => {
    const figure = document.createElement("figure");
    const img = document.createElement("img");
    img.alt = name;
    img.dataset.camera = name;
    const caption = document.createElement("figcaption");
    caption.textContent = name;
    figure.append(img, caption);
    return figure;
  }));
  const sid = status.scene_id;
  state.cameraUrls.forEach((url) => URL.revokeObjectURL(url));
  state.cameraUrls = [];
  await Promise.all(names.map(async (name) => {
    const url = await blobUrl(`/v1/scenes/${sid}/cameras/${encodeURIComponent(name)}`);
    state.cameraUrls.push(url);
    if (state.sceneId === sid) box.querySelector(`img[data-camera="${CSS.escape(name)}"]`).src = url;
  })).catch(showError);
}

// ------------------------------------------------------------------------------------------ BEV

function heights() {
  return [Number($("z-min").value), Number($("z-max").value)];
}

function onSlide(event) {
  // Keep the band non-empty: the slider being moved pushes the other one along (steps are one voxel, 0.4 m).
  const [low, high] = heights();
  if (low >= high) {
    if (event.target.id === "z-min") $("z-max").value = Math.min(5.4, low + 0.4).toFixed(1);
    else $("z-min").value = Math.max(-1, high - 0.4).toFixed(1);
  }
  const [zMin, zMax] = heights();
  $("z-min-value").textContent = `${zMin.toFixed(1)} m`;
  $("z-max-value").textContent = `${zMax.toFixed(1)} m`;
}

async function loadBev() {
  if (!state.sceneId) return;
  state.bevRequest?.abort();
  const request = state.bevRequest = new AbortController();
  const [zMin, zMax] = heights();
  const img = $("bev");
  img.classList.add("stale");
  $("bev-status").hidden = Boolean(state.bevUrl);  // the old picture, dimmed, says enough
  $("bev-status").textContent = "computing the occupancy…";
  const path = `/v1/scenes/${state.sceneId}/bev.png?z_min=${zMin}&z_max=${zMax}`;
  try {
    const url = await blobUrl(path, request.signal);
    if (state.bevUrl) URL.revokeObjectURL(state.bevUrl);
    img.src = state.bevUrl = url;
    img.hidden = false;
    img.dataset.band = `${zMin},${zMax}`;
    $("bev-status").hidden = true;
  } catch (error) {
    if (error.name !== "AbortError") {
      $("bev-status").textContent = "no picture";
      $("bev-status").hidden = false;
      showError(error);
    }
  } finally {
    if (state.bevRequest === request) {
      img.classList.remove("stale");
      state.bevRequest = null;
    }
  }
}

// ------------------------------------------------------------------------------------------ chat

function addTurn(question) {
  const turn = document.createElement("div");
  turn.className = "turn";
  const q = document.createElement("div");
  q.className = "q";
  q.textContent = question;
  const a = document.createElement("div");
  a.className = "a";
  const details = document.createElement("div");
  details.className = "details";
  turn.append(q, a, details);
  $("transcript").append(turn);
  return { answer: a, details };
}

// Server-sent events from a fetch body: EventSource cannot POST. Yields each event's parsed JSON data.
async function* sseEvents(response) {
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    buffer += value;
    const blocks = buffer.split(/\r?\n\r?\n/);
    buffer = blocks.pop();
    for (const block of blocks) {
      const data = block.split(/\r?\n/).filter((l) => l.startsWith("data:")).map((l) => l.slice(5).trimStart());
      if (data.length) yield JSON.parse(data.join("\n"));
    }
  }
}

async function ask(event) {
  event.preventDefault();
  if (!state.sceneId) {
    showError(new Error("question: generate or upload a scene first"));
    return;
  }
  const question = $("question").value.trim();
  if (!question) return;
  clearError();
  const { answer, details } = addTurn(question);
  const request = state.answerRequest = new AbortController();
  $("ask-button").disabled = true;
  $("stop-button").hidden = false;
  let text = "";
  try {
    const response = await api(`/v1/scenes/${state.sceneId}/answer`, {
      method: "POST",
      headers: { "Content-Type": "application/json", Accept: "text/event-stream" },
      body: JSON.stringify({ question, max_new_tokens: Number($("max-tokens").value), stream: true }),
      signal: request.signal,
    });
    for await (const data of sseEvents(response)) {
      if (data.error) throw new ApiError("stream", data.error_type, data.error);
      if (data.generated_text == null) {
        text += data.token.text;
        answer.textContent = text;
      } else {
        answer.textContent = data.generated_text;  // the whole answer (a stop string is cut off)
        const d = data.details;
        details.textContent = `${d.finish_reason}, ${d.generated_tokens} tokens (prompt ${d.prompt_tokens})`;
      }
      $("transcript").scrollTop = $("transcript").scrollHeight;
    }
  } catch (error) {
    if (error.name === "AbortError") {
      details.textContent = "stopped";
    } else {
      answer.classList.add("failed");
      answer.textContent = text || "(no answer)";
      details.textContent = `${error.type || "error"}: ${error.message}`;
      showError(error);
    }
  } finally {
    state.answerRequest = null;
    $("ask-button").disabled = false;
    $("stop-button").hidden = true;
  }
}

// ------------------------------------------------------------------------------------------ wiring

async function withButton(button, work) {
  clearError();
  button.disabled = true;
  try {
    await work();
  } catch (error) {
    showError(error);
  } finally {
    button.disabled = false;
  }
}

function start() {
  $("key-form").addEventListener("submit", (event) => {
    event.preventDefault();
    state.key = $("key-input").value.trim();
    sessionStorage.setItem(KEY_STORAGE, state.key);
    $("key-input").value = "";
    clearError();
    loadModelCard();
  });
  $("error-close").addEventListener("click", clearError);
  $("generate-form").addEventListener("submit", generateScene);
  $("scene-file").addEventListener("change", uploadScene);
  for (const id of ["z-min", "z-max"]) {
    $(id).addEventListener("input", onSlide);
    $(id).addEventListener("change", loadBev);  // on release: one picture per move, not one per pixel
  }
  $("ask-form").addEventListener("submit", ask);
  $("stop-button").addEventListener("click", () => state.answerRequest?.abort());
  loadModelCard();
}

start();
