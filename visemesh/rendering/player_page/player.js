// visemesh's player: the talking face of one session, in WebGL2, from the files beside it.
//
// player_data.js (written by the player stage) sets window.VISEMESH_DATA: the session's
// animation.glb, its speech as WAV, the render stage's camera (the same clip-from-scanner
// matrix, frame size and rate), and the report's figures, all as plain data (base64 for
// bytes), so the page works opened from disk, where a browser refuses to fetch files.
//
// Each frame does what the render stage does (docs/method.md step 5): the mesh is the
// neutral plus every morph target times its weight (the viseme meshes blended with the
// weights), and each pixel is the weighted sum, in linear light, of the visemes' own textures
// (the paper's texture blend), then encoded to sRGB. The weights at time t are the glb's
// animation sampled at the audio's currentTime (linear between the frames' samples).
"use strict";

(function () {
  const D = window.VISEMESH_DATA;
  const MAX_ACTIVE = 8; // visemes blended at once (the shader's arrays)

  function bytesOf(base64) {
    const text = atob(base64);
    const out = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i++) out[i] = text.charCodeAt(i);
    return out;
  }

  function parseGlb(bytes) {
    const dv = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    if (dv.getUint32(0, true) !== 0x46546c67) throw new Error("animation.glb: not a glTF binary");
    const jsonLength = dv.getUint32(12, true);
    const json = JSON.parse(new TextDecoder().decode(bytes.subarray(20, 20 + jsonLength)));
    const binLength = dv.getUint32(20 + jsonLength, true);
    const bin = bytes.slice(28 + jsonLength, 28 + jsonLength + binLength);
    return { json, bin };
  }

  function viewBytes(glb, index) {
    const view = glb.json.bufferViews[index];
    const start = view.byteOffset || 0;
    return glb.bin.slice(start, start + view.byteLength);
  }

  function accessor(glb, index) {
    const acc = glb.json.accessors[index];
    const width = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4 }[acc.type];
    const Type = { 5126: Float32Array, 5123: Uint16Array, 5125: Uint32Array }[acc.componentType];
    const view = glb.json.bufferViews[acc.bufferView];
    const start = (view.byteOffset || 0) + (acc.byteOffset || 0);
    const count = acc.count * width;
    return new Type(glb.bin.buffer.slice(start, start + count * Type.BYTES_PER_ELEMENT));
  }

  function compile(gl, kind, source) {
    const shader = gl.createShader(kind);
    gl.shaderSource(shader, source);
    gl.compileShader(shader);
    if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) {
      throw new Error("shader: " + gl.getShaderInfoLog(shader));
    }
    return shader;
  }

  const VERTEX = `#version 300 es
uniform mat4 mvp;
in vec3 position;
in vec2 texcoord;
out vec2 v_uv;
void main() {
  v_uv = texcoord;
  gl_Position = mvp * vec4(position, 1.0);
}`;

  const FRAGMENT = `#version 300 es
precision highp float;
precision highp sampler2DArray;
uniform sampler2DArray textures;
uniform float weight[${MAX_ACTIVE}];
uniform int layer[${MAX_ACTIVE}];
in vec2 v_uv;
out vec4 colour;
vec3 encode(vec3 c) {
  c = clamp(c, 0.0, 1.0);
  return mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}
void main() {
  vec3 c = vec3(0.0);
  for (int i = 0; i < ${MAX_ACTIVE}; ++i) {
    if (weight[i] > 0.0) c += weight[i] * texture(textures, vec3(v_uv, float(layer[i]))).rgb;
  }
  colour = vec4(encode(c), 1.0);
}`;

  class Face {
    constructor(canvas, glb) {
      const json = glb.json;
      const primitive = json.meshes[0].primitives[0];
      this.names = json.meshes[0].extras.targetNames;
      this.base = accessor(glb, primitive.attributes.POSITION);
      this.targets = primitive.targets.map((t) => accessor(glb, t.POSITION));
      this.positions = new Float32Array(this.base.length);
      const sampler = json.animations[0].samplers[0];
      this.times = accessor(glb, sampler.input);
      this.samples = accessor(glb, sampler.output);
      // No multisampling: with software WebGL (a machine without a GPU) it halved the frame
      // rate, and the frames match the render stage's (4x multisampled) as closely without it
      const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: false });
      if (!gl) throw new Error("this browser has no WebGL2");
      this.gl = gl;
      const program = gl.createProgram();
      gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, VERTEX));
      gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT));
      gl.linkProgram(program);
      if (!gl.getProgramParameter(program, gl.LINK_STATUS)) {
        throw new Error("program: " + gl.getProgramInfoLog(program));
      }
      this.program = program;
      gl.useProgram(program);
      this.positionBuffer = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, this.positionBuffer);
      gl.bufferData(gl.ARRAY_BUFFER, this.base, gl.DYNAMIC_DRAW);
      const at = gl.getAttribLocation(program, "position");
      gl.enableVertexAttribArray(at);
      gl.vertexAttribPointer(at, 3, gl.FLOAT, false, 0, 0);
      const uv = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, uv);
      gl.bufferData(gl.ARRAY_BUFFER, accessor(glb, primitive.attributes.TEXCOORD_0), gl.STATIC_DRAW);
      const ut = gl.getAttribLocation(program, "texcoord");
      gl.enableVertexAttribArray(ut);
      gl.vertexAttribPointer(ut, 2, gl.FLOAT, false, 0, 0);
      const indices = accessor(glb, primitive.indices);
      this.count = indices.length;
      this.indexType = indices instanceof Uint32Array ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT;
      const ib = gl.createBuffer();
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, indices, gl.STATIC_DRAW);
      gl.uniformMatrix4fv(gl.getUniformLocation(program, "mvp"), false, new Float32Array(D.mvp));
      this.weightAt = gl.getUniformLocation(program, "weight");
      this.layerAt = gl.getUniformLocation(program, "layer");
      gl.enable(gl.DEPTH_TEST);
      gl.disable(gl.CULL_FACE);
      const bg = D.background_linear;
      this.clear = [bg, bg, bg].map(encode1);
      this.frames = 0;
    }

    async loadTextures(glb) {
      // each viseme's own texture, as the material's extras list them (sRGB, 8-bit): one
      // layer of an sRGB texture array each, which the sampler decodes to linear
      const json = glb.json;
      const gl = this.gl;
      const listed = json.materials[0].extras.visemeTextures;
      const bitmaps = [];
      for (const t of listed) {
        const image = json.images[json.textures[t].source];
        const blob = new Blob([viewBytes(glb, image.bufferView)], { type: image.mimeType });
        bitmaps.push(
          await createImageBitmap(blob, { colorSpaceConversion: "none", premultiplyAlpha: "none" })
        );
      }
      const size = bitmaps[0].width;
      const tex = gl.createTexture();
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D_ARRAY, tex);
      gl.texStorage3D(gl.TEXTURE_2D_ARRAY, 1, gl.SRGB8_ALPHA8, size, bitmaps[0].height, bitmaps.length);
      gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
      gl.pixelStorei(gl.UNPACK_COLORSPACE_CONVERSION_WEBGL, gl.NONE);
      gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
      bitmaps.forEach((bitmap, i) => {
        gl.texSubImage3D(gl.TEXTURE_2D_ARRAY, 0, 0, 0, i, size, bitmap.height, 1, gl.RGBA, gl.UNSIGNED_BYTE, bitmap);
      });
      gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
      gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
      gl.uniform1i(gl.getUniformLocation(this.program, "textures"), 0);
    }

    weights(t) {
      // the animation's samples at t seconds, linear between frames, held at the ends
      const n = this.names.length;
      const last = this.times.length - 1;
      const f = Math.min(Math.max(t * D.fps, 0), last);
      const i = Math.min(Math.floor(f), last);
      const j = Math.min(i + 1, last);
      const a = f - i;
      const w = new Float32Array(n);
      for (let v = 0; v < n; v++) {
        w[v] = (1 - a) * this.samples[i * n + v] + a * this.samples[j * n + v];
      }
      return w;
    }

    draw(w) {
      const gl = this.gl;
      const p = this.positions;
      p.set(this.base);
      const active = [];
      for (let v = 0; v < w.length; v++) {
        if (w[v] <= 0) continue;
        active.push(v);
        const d = this.targets[v];
        const k = w[v];
        for (let i = 0; i < p.length; i++) p[i] += k * d[i];
      }
      active.sort((a, b) => w[b] - w[a]);
      const weights = new Float32Array(MAX_ACTIVE);
      const layers = new Int32Array(MAX_ACTIVE);
      active.slice(0, MAX_ACTIVE).forEach((v, i) => {
        weights[i] = w[v];
        layers[i] = v;
      });
      gl.bindBuffer(gl.ARRAY_BUFFER, this.positionBuffer);
      gl.bufferSubData(gl.ARRAY_BUFFER, 0, p);
      gl.uniform1fv(this.weightAt, weights);
      gl.uniform1iv(this.layerAt, layers);
      gl.viewport(0, 0, gl.canvas.width, gl.canvas.height);
      gl.clearColor(this.clear[0], this.clear[1], this.clear[2], 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.drawElements(gl.TRIANGLES, this.count, this.indexType, 0);
      this.frames += 1;
    }
  }

  function encode1(c) {
    c = Math.min(Math.max(c, 0), 1);
    return c <= 0.0031308 ? 12.92 * c : 1.055 * Math.pow(c, 1 / 2.4) - 0.055;
  }

  // --- the scrubber: the waveform, the dominant viseme under it, the playhead -------------
  // The waveform and the viseme track do not change: drawn once, then copied under the
  // playhead each frame.
  function trackImage(width, height, face, duration) {
    const canvas = document.createElement("canvas");
    canvas.width = width;
    canvas.height = height;
    const g = canvas.getContext("2d");
    const wave = height * 0.62;
    g.fillStyle = "#111";
    g.fillRect(0, 0, width, height);
    g.strokeStyle = "#7fb0d0";
    g.beginPath();
    const peaks = D.waveform;
    for (let x = 0; x < width; x++) {
      const k = Math.floor((x / width) * (peaks.length / 2)) * 2;
      g.moveTo(x + 0.5, wave / 2 - (peaks[k + 1] * wave) / 2);
      g.lineTo(x + 0.5, wave / 2 - (peaks[k] * wave) / 2);
    }
    g.stroke();
    const frames = face.times.length;
    const n = face.names.length;
    g.font = "11px sans-serif";
    let start = 0;
    let current = -1;
    for (let i = 0; i <= frames; i++) {
      let best = -1;
      if (i < frames) {
        let top = -1;
        for (let v = 0; v < n; v++) {
          if (face.samples[i * n + v] > top) {
            top = face.samples[i * n + v];
            best = v;
          }
        }
      }
      if (best !== current || i === frames) {
        if (current >= 0) {
          const x0 = (start / D.fps / duration) * width;
          const x1 = (i / D.fps / duration) * width;
          g.fillStyle = `hsl(${(current * 360) / n}, 55%, 45%)`;
          g.fillRect(x0, wave + 4, Math.max(x1 - x0 - 1, 1), height - wave - 8);
          if (x1 - x0 > 18) {
            g.fillStyle = "#fff";
            g.fillText(face.names[current], x0 + 2, height - 8);
          }
        }
        current = best;
        start = i;
      }
    }
    return canvas;
  }

  function drawTrack(canvas, image, t, duration) {
    const g = canvas.getContext("2d");
    g.drawImage(image, 0, 0);
    g.fillStyle = "#ff5";
    g.fillRect((t / duration) * canvas.width - 1, 0, 2, canvas.height);
  }

  function weightRows(table, face) {
    // one row per viseme, made once: a frame changes the bars' widths and the figures only
    table.innerHTML = face.names
      .map((name) => `<tr><td>${name}</td><td class="bar"><span></span></td><td></td></tr>`)
      .join("");
    return Array.from(table.rows, (row) => ({
      bar: row.cells[1].firstChild,
      figure: row.cells[2],
      shown: "",
    }));
  }

  function showWeights(rows, w) {
    rows.forEach((row, v) => {
      const text = w[v].toFixed(2);
      if (text === row.shown) return;
      row.shown = text;
      row.figure.textContent = text;
      row.bar.style.width = `${Math.round(w[v] * 100)}%`;
    });
  }

  function reportHtml() {
    const r = D.report;
    const parts = [];
    parts.push(`<h2>Contact sheet</h2><a href="${r.contact_sheet}">` +
      `<img class="sheet" src="${r.contact_sheet}" alt="contact sheet"></a>`);
    parts.push("<h2>Fit, per viseme</h2><table class=\"figures\"><tr><th>viseme</th>" +
      "<th>face mean mm</th><th>face p95 mm</th><th>lips p95 mm</th><th>landmarks</th>" +
      "<th>colour dE2000 before / after</th><th>error map</th></tr>");
    for (const v of r.visemes) {
      const fit = r.fit[v] || {};
      const colour = r.colour[v] || {};
      parts.push(`<tr><td>${v}</td><td>${fmt(fit.face_mean_mm)}</td><td>${fmt(fit.face_p95_mm)}</td>` +
        `<td>${fmt(fit.lips_p95_mm)}</td><td>${fit.landmarks || ""}</td>` +
        `<td>${fmt(colour.before)} / ${fmt(colour.after)}</td>` +
        `<td><a href="${fit.error_map}"><img class="errmap" src="${fit.error_map}" ` +
        `alt="fit error ${v}"></a></td></tr>`);
    }
    parts.push("</table>");
    parts.push(`<h2>Run</h2><pre>${escapeHtml(JSON.stringify(r.run, null, 1))}</pre>`);
    return parts.join("\n");
  }

  function fmt(x) {
    return typeof x === "number" ? x.toFixed(2) : "";
  }

  function escapeHtml(s) {
    return s.replace(/[&<>]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;" })[c]);
  }


  // -- live mode (visemesh live): cues over a WebSocket from the server that serves the page --
  const EASES = {
    sine: (u) => (1 - Math.cos(Math.PI * u)) / 2,
    linear: (u) => u,
    cubic: (u) => u * u * (3 - 2 * u),
  };

  class Live {
    // Each cue eases the face from the shape it shows to the cue's viseme over one frame with
    // the session's interpolation (cohen-massaro: sine); a closure's full weight is held for a
    // frame before the next cue's ease begins (visemesh/speech/live_cues.py).
    constructor(face, onChange) {
      this.face = face;
      this.onChange = onChange;
      this.frameMs = 1000 / D.fps;
      this.ease = EASES.sine;
      this.from = this.oneHot(0);
      this.to = this.oneHot(0);
      this.at = -Infinity; // when the ease toward `to` began (ms, performance clock)
      this.queue = [];
      this.latencies = [];
      this.state = "connecting";
      this.connect();
    }
    oneHot(index) {
      const w = new Float32Array(this.face.names.length);
      w[index] = 1;
      return w;
    }
    now() {
      return performance.timeOrigin + performance.now();
    }
    connect() {
      const socket = new WebSocket(`ws://${location.host}/live`);
      socket.onmessage = (event) => this.message(socket, JSON.parse(event.data));
      socket.onopen = () => this.status("connected");
      socket.onclose = () => {
        // the server went away or has not come yet: try again, as a page left open should
        this.status(this.state === "ended" ? "ended" : "reconnecting");
        if (this.state !== "ended") setTimeout(() => this.connect(), 500);
      };
    }
    status(text) {
      this.state = text;
      this.onChange();
    }
    message(socket, m) {
      if (m.type === "hello") {
        this.start = m.start_ms;
        this.ease = EASES[m.interpolation] || EASES.sine;
        if (m.cues.length) this.show(m.cues[m.cues.length - 1], this.now(), false);
      } else if (m.type === "clock") {
        this.start = m.start_ms;
      } else if (m.type === "cue") {
        const received = this.now();
        socket.send(JSON.stringify({ type: "ack", id: m.id, received_ms: received }));
        if (this.start != null) this.latencies.push(received - (this.start + m.time_s * 1000));
        this.show(m, received, true);
      } else if (m.type === "end") {
        this.status("ended");
      }
    }
    show(cue, received, hold) {
      const index = this.face.names.indexOf(cue.viseme);
      if (index < 0) return;
      this.queue.push({ index, at: received, closure: hold && cue.closure });
    }
    weights(t) {
      // take the cues due: each begins no sooner than the closure before it has reached its
      // full weight and been held there a frame, and eases from the face shown when it begins
      while (this.queue.length) {
        const held = this.lastClosure ? this.at + this.frameMs * 2 : -Infinity;
        const begins = Math.max(this.queue[0].at, held);
        if (begins > t) break;
        const next = this.queue.shift();
        this.from = this.current(begins);
        this.to = this.oneHot(next.index);
        this.at = begins;
        this.lastClosure = next.closure;
      }
      return this.current(t);
    }
    current(t) {
      const u = Math.min(Math.max((t - this.at) / this.frameMs, 0), 1);
      const e = this.ease(u);
      const w = new Float32Array(this.to.length);
      for (let v = 0; v < w.length; v++) w[v] = (1 - e) * this.from[v] + e * this.to[v];
      return w;
    }
    latency() {
      const recent = this.latencies.slice(-50).sort((a, b) => a - b);
      return recent.length ? recent[Math.floor(recent.length / 2)] : null;
    }
  }

  async function main() {
    document.title = `visemesh: ${D.session}`;
    document.getElementById("title").textContent = `${D.session}: the talking face`;
    const canvas = document.getElementById("face");
    canvas.width = D.size[0];
    canvas.height = D.size[1];
    const glb = parseGlb(bytesOf(D.glb));
    const face = new Face(canvas, glb);
    await face.loadTextures(glb);
    const audio = document.getElementById("audio");
    audio.src = "data:audio/wav;base64," + D.audio;
    const duration = D.duration_s;
    const track = document.getElementById("track");
    const table = document.getElementById("weights");
    const button = document.getElementById("play");
    const clock = document.getElementById("time");
    document.getElementById("report").innerHTML = reportHtml();
    const still = trackImage(track.width, track.height, face, duration);
    const rows = weightRows(table, face);
    let shownAt = -1;
    let held = false; // a script drew a moment of its own (showAt): the loop leaves it be
    function show(t) {
      const w = face.weights(t);
      face.draw(w);
      drawTrack(track, still, t, duration);
      showWeights(rows, w);
      clock.textContent = `${t.toFixed(2)} / ${duration.toFixed(2)} s`;
      shownAt = t;
    }
    function tick() {
      if (!held && (!audio.paused || audio.currentTime !== shownAt)) show(audio.currentTime);
      requestAnimationFrame(tick);
    }
    button.addEventListener("click", () => {
      if (audio.paused) {
        // a pause before playing has begun cancels the play: that is no error
        audio.play().catch((error) => {
          if (error.name !== "AbortError") throw error;
        });
      } else audio.pause();
    });
    audio.addEventListener("play", () => {
      held = false;
      button.textContent = "Pause";
    });
    audio.addEventListener("pause", () => (button.textContent = "Play"));
    audio.addEventListener("ended", () => (button.textContent = "Play"));
    function seekTo(event) {
      held = false;
      const box = track.getBoundingClientRect();
      audio.currentTime = Math.min(Math.max((event.clientX - box.left) / box.width, 0), 1) * duration;
    }
    // pointer events: a mouse, a pen or a finger scrubs alike
    track.addEventListener("pointerdown", (e) => {
      track.setPointerCapture(e.pointerId);
      seekTo(e);
    });
    track.addEventListener("pointermove", (e) => track.hasPointerCapture(e.pointerId) && seekTo(e));
    window.addEventListener("keydown", (e) => {
      if (e.code !== "Space" || e.target.tagName === "BUTTON") return;
      e.preventDefault();
      button.click();
    });
    const liveMode = new URLSearchParams(location.search).has("live");
    if (liveMode) {
      // the live face instead of the recorded one: no audio, scrubber or recorded weights
      button.hidden = true;
      track.hidden = true;
      let live = null;
      const label = () => {
        const ms = live && live.latency();
        clock.textContent =
          `live: ${live ? live.state : "connecting"}` +
          (ms == null ? "" : `, latency ${ms.toFixed(0)} ms (median of the last 50 cues)`);
      };
      live = new Live(face, label);
      window.visemeshLive = live;
      let labelled = 0;
      const liveTick = () => {
        const t = live.now();
        const w = live.weights(t);
        face.draw(w);
        showWeights(rows, w);
        if (t - labelled > 250) {
          label();
          labelled = t;
        }
        requestAnimationFrame(liveTick);
      };
      requestAnimationFrame(liveTick);
      document.body.dataset.ready = "yes";
      return;
    }
    show(0);
    requestAnimationFrame(tick);
    // for tests and scripts: draw a moment now, and measure the frame rate of the draw loop
    window.visemeshPlayer = {
      audio,
      face,
      duration,
      showAt(t) {
        // draws the moment t seconds in and returns the face's pixels as a PNG data URL (read
        // in the task that drew them: the drawing buffer is not kept after it)
        held = true;
        show(t);
        return canvas.toDataURL("image/png");
      },
      measureFps(seconds) {
        held = true;
        return new Promise((resolve) => {
          const start = performance.now();
          const first = face.frames;
          let t = 0;
          function step() {
            show(t);
            t = (t + 1 / D.fps) % duration;
            if (performance.now() - start < seconds * 1000) requestAnimationFrame(step);
            else resolve(((face.frames - first) * 1000) / (performance.now() - start));
          }
          requestAnimationFrame(step);
        });
      },
    };
    document.body.dataset.ready = "yes";
  }

  main().catch((error) => {
    document.body.dataset.ready = "failed";
    const box = document.getElementById("error");
    box.textContent = String(error);
    box.hidden = false;
    console.error(error);
  });
})();
