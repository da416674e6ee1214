// fovden view: the page. The pointer on the image is the gaze of the next frame the server
// denoises; frames arrive over the WebSocket as one binary message each:
//   uint32 little-endian n | n bytes of JSON header | image 0 | image 1 (split view)
// Coordinates sent to the server are continuous frame pixels (x right, y down, origin at the
// top-left corner of pixel (0, 0)), the convention of `fovden denoise --gaze`.
(() => {
  'use strict';
  const $ = (id) => document.getElementById(id);
  const METHOD_KEYS = ['noisy', 'foveated', 'full', 'reference', 'oidn'];   // keys 1..5
  const LABELS = { noisy: 'noisy input', foveated: 'foveated', full: 'full (not foveated)',
                   reference: 'reference', oidn: 'OIDN' };
  const params = new URLSearchParams(location.search);
  const state = {
    hello: null, meta: null, ws: null, W: 0, H: 0, split: false, divider: 0.5, layers: false,
    playing: true, shown: 0, arrivals: [], latencies: [], bitmaps: [], pointer: null,
    session: sessionStorage.getItem('fovden-session'), connects: 0,
  };
  window.fovden = state;   // for the console and the browser tests

  const frame = $('frame'), overlay = $('overlay'), box = $('frame-box'), divider = $('divider');
  const ctx = frame.getContext('2d'), octx = overlay.getContext('2d');

  function send(obj) {
    if (state.ws && state.ws.readyState === WebSocket.OPEN) state.ws.send(JSON.stringify(obj));
  }
  function message(text) { $('st-msg').textContent = text || ''; }

  // ------------------------------------------------------------------ connection
  function connect() {
    const q = new URLSearchParams();
    if (state.session) q.set('session', state.session);
    if (params.get('paused') === '1' && state.connects === 0) q.set('paused', '1');
    const ws = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws?${q}`);
    ws.binaryType = 'arraybuffer';
    state.ws = ws;
    state.connects += 1;
    ws.onmessage = (ev) => (typeof ev.data === 'string' ? onText(JSON.parse(ev.data)) : onFrame(ev.data));
    ws.onclose = (ev) => {
      if (state.ws !== ws) return;
      if (ev.code === 4001) {   // another page (a duplicated tab) took this session: start a new one
        state.session = null;
        sessionStorage.removeItem('fovden-session');
      }
      $('st-frame').textContent = 'disconnected: reconnecting…';
      setTimeout(connect, 1000);
    };
  }

  function onText(msg) {
    if (msg.type === 'hello') return setup(msg);
    if (msg.type === 'error') message(msg.message);
  }

  function fillSelect(sel, values, label) {
    sel.innerHTML = '';
    for (const v of values) {
      const o = document.createElement('option');
      o.value = String(v);
      o.textContent = label(v);
      sel.appendChild(o);
    }
  }

  function setup(h) {
    state.hello = h;
    state.W = h.width; state.H = h.height;
    state.session = h.session;
    sessionStorage.setItem('fovden-session', h.session);
    frame.width = h.width; frame.height = h.height;
    fillSelect($('view-a'), h.methods, (m) => LABELS[m] || m);
    fillSelect($('view-b'), h.methods, (m) => LABELS[m] || m);
    fillSelect($('speed'), h.speeds, (s) => (s === 0 ? 'max' : `${s}x`));
    fillSelect($('source'), h.sources, (s) => s);
    $('view-a').value = h.views[0];
    $('view-b').value = h.views[1] || (h.methods.includes('reference') ? 'reference' : 'full');
    state.split = !!h.views[1];
    $('split').checked = state.split;
    $('speed').value = String(h.speed);
    $('source').value = h.source;
    setPlaying(h.playing, false);
    $('download').href = h.record_url;
    $('download').download = `gaze-s${h.number}.csv`;
    if (h.oidn_unavailable) message(`OIDN view off: ${h.oidn_unavailable}`);
    $('st-frame').textContent = h.resumed ? 'resumed' : 'connected';
    layout();
  }

  function sendView() {
    send({ type: 'view', a: $('view-a').value, b: state.split ? $('view-b').value : null });
  }

  function setPlaying(playing, tell = true) {
    state.playing = playing;
    $('play').textContent = playing ? 'pause' : 'play';
    if (tell) send({ type: playing ? 'play' : 'pause' });
  }

  // ------------------------------------------------------------------ frames
  async function onFrame(buf) {
    const n = new DataView(buf).getUint32(0, true);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
    let at = 4 + n;
    const blobs = header.sizes.map((size) => {
      const b = new Blob([new Uint8Array(buf, at, size)], { type: 'image/jpeg' });
      at += size;
      return b;
    });
    const bitmaps = await Promise.all(blobs.map((b) => createImageBitmap(b)));
    requestAnimationFrame(() => show(header, bitmaps));
  }

  function show(h, bitmaps) {
    for (const b of state.bitmaps) b.close();
    state.bitmaps = bitmaps;
    state.meta = h;
    draw();
    const now = performance.now();
    if (!h.rerender) {
      state.arrivals.push(now);
      if (state.arrivals.length > 30) state.arrivals.shift();
    }
    if (state.playing && h.gaze_new && h.source === 'pointer' && h.gaze_t !== null) {   // not a step's wait
      state.latencies.push(now - h.gaze_t);   // pointer event -> this frame, which used it, on screen
      if (state.latencies.length > 30) state.latencies.shift();
    }
    state.shown += 1;
    send({ type: 'ack', seq: h.seq });
    stats(h);
  }

  function draw() {
    const h = state.meta;
    if (!h || !state.bitmaps.length) return;
    ctx.drawImage(state.bitmaps[0], 0, 0);
    const split = state.bitmaps.length > 1;
    if (split) {
      const x = Math.round(state.divider * state.W);
      ctx.save();
      ctx.beginPath();
      ctx.rect(x, 0, state.W - x, state.H);
      ctx.clip();
      ctx.drawImage(state.bitmaps[1], 0, 0);
      ctx.restore();
    }
    divider.hidden = !split;
    $('tag-b').hidden = !split;
    $('tag-a').textContent = LABELS[h.views[0]] || h.views[0];
    if (split) $('tag-b').textContent = LABELS[h.views[1]] || h.views[1];
    divider.style.left = `${state.divider * 100}%`;
    drawOverlay();
  }

  // The layer map: layer i's ring (radius, dashed inner edge of its fade band), core box and a
  // tint of the region where it contributes, in the colours of fovden.foveation_plot.
  function drawOverlay() {
    const r = box.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
    overlay.width = Math.max(1, Math.round(r.width * dpr));
    overlay.height = Math.max(1, Math.round(r.height * dpr));
    octx.clearRect(0, 0, overlay.width, overlay.height);
    const h = state.meta;
    if (!h || !state.hello) return;
    const s = overlay.width / state.W, L = h.layout, cols = state.hello.colours;
    const rgb = (c, a) => `rgba(${c.map((v) => Math.round(v * 255)).join(',')},${a})`;
    const gx = L.gaze[0] * s, gy = L.gaze[1] * s;
    if (state.layers) {
      const n = L.radii.length;
      octx.fillStyle = rgb(cols[n % cols.length], 0.10);
      octx.fillRect(0, 0, overlay.width, overlay.height);
      for (let i = n - 1; i >= 0; i--) {
        octx.fillStyle = rgb(cols[i], 0.12);
        octx.beginPath(); octx.arc(gx, gy, L.radii[i] * s, 0, 2 * Math.PI); octx.fill();
      }
      octx.lineWidth = Math.max(1, 1.5 * dpr);
      octx.font = `${Math.round(11 * dpr)}px system-ui, sans-serif`;
      for (let i = 0; i < n; i++) {
        const c = cols[i], rad = L.radii[i] * s;
        octx.strokeStyle = rgb(c, 1);
        octx.setLineDash([]);
        octx.beginPath(); octx.arc(gx, gy, rad, 0, 2 * Math.PI); octx.stroke();
        octx.setLineDash([4 * dpr, 3 * dpr]);
        octx.beginPath(); octx.arc(gx, gy, Math.max(0, rad - L.bands[i] * s), 0, 2 * Math.PI); octx.stroke();
        const b = L.boxes[i];
        if (b) {
          octx.setLineDash([1.5 * dpr, 2.5 * dpr]);
          octx.strokeRect(b[0] * s, b[1] * s, (b[2] - b[0]) * s, (b[3] - b[1]) * s);
        }
        octx.setLineDash([]);
        octx.fillStyle = rgb(c, 1);
        octx.fillText(`L${i + 1}`, gx + rad * 0.7071 + 2 * dpr, gy - rad * 0.7071 - 2 * dpr);
      }
    }
    if (state.layers || h.source !== 'pointer') {   // where the frame's gaze was
      octx.setLineDash([]);
      octx.strokeStyle = 'rgba(255,40,40,0.95)';
      octx.lineWidth = Math.max(1, 2 * dpr);
      octx.beginPath(); octx.arc(gx, gy, 5 * dpr, 0, 2 * Math.PI); octx.stroke();
    }
  }

  function median(xs) {
    if (!xs.length) return NaN;
    const s = [...xs].sort((a, b) => a - b);
    return s[Math.floor(s.length / 2)];
  }

  function stats(h) {
    const hello = state.hello;
    $('st-frame').textContent = `session ${hello.number} · pass ${h.pass} · frame ${h.frame + 1}/${hello.frames}`;
    const a = state.arrivals;
    const fps = a.length > 1 ? (1000 * (a.length - 1)) / (a[a.length - 1] - a[0]) : NaN;
    $('st-fps').textContent = state.playing && isFinite(fps) ? `${fps.toFixed(1)} fps` : (state.playing ? '' : 'paused');
    const ms = h.ms;
    $('st-ms').textContent = `denoise ms: foveated ${ms.foveated.toFixed(1)}` +
      (ms.full !== undefined ? ` · full ${ms.full.toFixed(1)}` : '') +
      (ms.oidn !== undefined ? ` · OIDN ${ms.oidn.toFixed(1)}` : '');
    const lat = median(state.latencies);
    if (h.source === 'external' && h.gaze_age_ms !== null) {
      $('st-lat').textContent = `tracker sample age at send ${h.gaze_age_ms.toFixed(0)} ms`;
    } else {
      $('st-lat').textContent = isFinite(lat) ? `gaze→display ${lat.toFixed(0)} ms (median)`
        : `gaze→display: ${state.playing ? 'move the pointer' : 'measured while playing'}`;
    }
    $('st-gaze').textContent = `gaze ${h.gaze[0].toFixed(1)}, ${h.gaze[1].toFixed(1)} (${h.source})`;
    if (h.errors && h.errors.length) message(h.errors.join('; '));
  }

  // ------------------------------------------------------------------ layout and input
  function layout() {
    if (!state.W) return;
    const st = $('stage').getBoundingClientRect();
    const scale = Math.min(st.width / state.W, st.height / state.H);
    box.style.width = `${Math.floor(state.W * scale)}px`;
    box.style.height = `${Math.floor(state.H * scale)}px`;
    draw();
  }
  window.addEventListener('resize', layout);

  let dragging = false;
  box.addEventListener('pointermove', (e) => {
    const r = box.getBoundingClientRect();
    if (dragging) {
      state.divider = Math.min(1, Math.max(0, (e.clientX - r.left) / r.width));
      draw();
    }
    if (!state.W) return;
    const x = ((e.clientX - r.left) / r.width) * state.W, y = ((e.clientY - r.top) / r.height) * state.H;
    state.pointer = [x, y];
    send({ type: 'gaze', x, y, t: e.timeStamp });   // the event's time, on performance.now()'s clock
  });
  divider.addEventListener('pointerdown', (e) => { dragging = true; divider.setPointerCapture(e.pointerId); });
  divider.addEventListener('pointerup', () => { dragging = false; });

  $('view-a').addEventListener('change', sendView);
  $('view-b').addEventListener('change', sendView);
  $('split').addEventListener('change', () => { state.split = $('split').checked; sendView(); });
  $('layers').addEventListener('change', () => { state.layers = $('layers').checked; draw(); });
  $('play').addEventListener('click', () => setPlaying(!state.playing));
  $('step').addEventListener('click', () => { setPlaying(false, false); send({ type: 'step' }); });
  $('speed').addEventListener('change', () => send({ type: 'speed', value: Number($('speed').value) }));
  $('source').addEventListener('change', () => send({ type: 'source', value: $('source').value }));

  document.addEventListener('keydown', (e) => {
    if (e.target instanceof HTMLSelectElement || !state.hello) return;
    const k = e.key;
    if (k === ' ') { e.preventDefault(); setPlaying(!state.playing); }
    else if (k === '.') { setPlaying(false, false); send({ type: 'step' }); }
    else if (k >= '1' && k <= '5') {
      const m = METHOD_KEYS[Number(k) - 1];
      if (state.hello.methods.includes(m)) { $('view-a').value = m; sendView(); }
    } else if (k === 'x') { state.split = !state.split; $('split').checked = state.split; sendView(); }
    else if (k === 'l') { state.layers = !state.layers; $('layers').checked = state.layers; draw(); }
  });

  connect();
})();
