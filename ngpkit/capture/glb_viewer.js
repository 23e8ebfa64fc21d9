/*
 * ngpkit's GLB viewer: draws a textured glTF binary (.glb) in a <canvas> with WebGL (2, else 1),
 * orbiting on drag and zooming on the wheel (double-click resets the view).
 *
 * Why it is written here rather than taken from three.js or <model-viewer>: the capture page
 * (`ngp capture`, DIR/index.html) must open from the file system on a machine with no network,
 * and ngpkit ships no vendored copy of a third-party library. The meshes ngpkit writes
 * (ngpkit/export/texture.py) use a small part of glTF 2.0: triangles with POSITION,
 * optionally NORMAL, TEXCOORD_0 and indices, and one material whose baseColorTexture is a PNG
 * in the binary chunk. That part is read here, with node transforms; other primitives are
 * skipped and said so. The texture holds the colour the radiance field shows at each surface
 * point, so it is drawn unlit, as baked.
 *
 * Browsers refuse fetch() of file:// URLs, so the page hands the file over as base64 text
 * (window.NGP_GLB, set by a <script src="mesh.glb.js"> data file beside it):
 *
 *   NgpGlbViewer.show(canvas, window.NGP_GLB, statusElement)
 *
 * When the first frame with its textures is drawn, canvas.dataset.state is "drawn" (or
 * "error", with the reason in the status element).
 */
(function (global) {
  "use strict";

  var GLB_MAGIC = 0x46546c67; // "glTF"
  var CHUNK_JSON = 0x4e4f534a;
  var CHUNK_BIN = 0x004e4942;
  var COMPONENTS = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4, MAT2: 4, MAT3: 9, MAT4: 16 };
  var ARRAYS = { 5120: Int8Array, 5121: Uint8Array, 5122: Int16Array, 5123: Uint16Array, 5125: Uint32Array,
                 5126: Float32Array };
  var TRIANGLES = 4;

  function base64Bytes(text) {
    var binary = atob(text);
    var bytes = new Uint8Array(binary.length);
    for (var i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
    return bytes;
  }

  /** {json, bin}: the JSON chunk parsed and the binary chunk (a Uint8Array) of a GLB file. */
  function parseGlb(bytes) {
    var view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    if (bytes.byteLength < 20 || view.getUint32(0, true) !== GLB_MAGIC) throw new Error("not a GLB file");
    if (view.getUint32(4, true) !== 2) throw new Error("GLB version " + view.getUint32(4, true) + " (2 is read)");
    var length = Math.min(view.getUint32(8, true), bytes.byteLength);
    var json = null, bin = null, offset = 12;
    while (offset + 8 <= length) {
      var size = view.getUint32(offset, true), type = view.getUint32(offset + 4, true), start = offset + 8;
      if (start + size > length) throw new Error("GLB chunk runs past the end of the file");
      if (type === CHUNK_JSON) json = JSON.parse(new TextDecoder().decode(bytes.subarray(start, start + size)));
      else if (type === CHUNK_BIN && bin === null) bin = bytes.subarray(start, start + size);
      offset = start + size + ((4 - (size % 4)) % 4);
    }
    if (json === null) throw new Error("GLB without a JSON chunk");
    return { json: json, bin: bin };
  }

  function bufferViewBytes(gltf, index) {
    var bv = gltf.json.bufferViews[index];
    if (!bv || bv.buffer !== 0 || gltf.bin === null) throw new Error("bufferView " + index + " is not in the GLB");
    var start = bv.byteOffset || 0;
    return { bytes: gltf.bin.subarray(start, start + bv.byteLength), stride: bv.byteStride || 0 };
  }

  /** An accessor's elements as a typed array of their component type (a copy, so aligned). */
  function readAccessor(gltf, index) {
    var a = gltf.json.accessors[index];
    var Type = ARRAYS[a.componentType], n = COMPONENTS[a.type];
    if (!Type || !n) throw new Error("accessor " + index + ": unsupported type");
    if (a.bufferView === undefined) return new Type(a.count * n); // all zeros, as glTF says
    var view = bufferViewBytes(gltf, a.bufferView);
    var element = n * Type.BYTES_PER_ELEMENT, stride = view.stride || element, start = a.byteOffset || 0;
    if (start + stride * (a.count - 1) + element > view.bytes.byteLength) throw new Error("accessor " + index + " runs past its bufferView");
    var out = new Uint8Array(a.count * element);
    if (stride === element) out.set(view.bytes.subarray(start, start + a.count * element));
    else for (var i = 0; i < a.count; i++) out.set(view.bytes.subarray(start + i * stride, start + i * stride + element), i * element);
    var values = new Type(out.buffer);
    if (a.normalized && Type !== Float32Array) {
      var scale = { 5120: 127, 5121: 255, 5122: 32767, 5123: 65535 }[a.componentType];
      var f = new Float32Array(values.length);
      for (var k = 0; k < values.length; k++) f[k] = Math.max(values[k] / scale, -1);
      return f;
    }
    return values;
  }

  // --- 4x4 matrices, column-major as WebGL and glTF store them --------------------------------
  function identity() { return [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]; }

  function multiply(a, b) {
    var out = new Array(16);
    for (var c = 0; c < 4; c++) for (var r = 0; r < 4; r++) {
      var s = 0;
      for (var k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      out[c * 4 + r] = s;
    }
    return out;
  }

  function fromTrs(node) {
    var t = node.translation || [0, 0, 0], q = node.rotation || [0, 0, 0, 1], s = node.scale || [1, 1, 1];
    var x = q[0], y = q[1], z = q[2], w = q[3];
    return [
      (1 - 2 * (y * y + z * z)) * s[0], 2 * (x * y + z * w) * s[0], 2 * (x * z - y * w) * s[0], 0,
      2 * (x * y - z * w) * s[1], (1 - 2 * (x * x + z * z)) * s[1], 2 * (y * z + x * w) * s[1], 0,
      2 * (x * z + y * w) * s[2], 2 * (y * z - x * w) * s[2], (1 - 2 * (x * x + y * y)) * s[2], 0,
      t[0], t[1], t[2], 1];
  }

  function perspective(fovY, aspect, near, far) {
    var f = 1 / Math.tan(fovY / 2), d = near - far;
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / d, -1, 0, 0, 2 * far * near / d, 0];
  }

  function lookAt(eye, target, up) {
    var z = normalize([eye[0] - target[0], eye[1] - target[1], eye[2] - target[2]]);
    var x = normalize(cross(up, z)), y = cross(z, x);
    return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
            -dot(x, eye), -dot(y, eye), -dot(z, eye), 1];
  }

  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function normalize(v) { var n = Math.sqrt(dot(v, v)) || 1; return [v[0] / n, v[1] / n, v[2] / n]; }

  /** The triangle primitives of the default scene, positions moved into the scene's frame. */
  function collectPrimitives(gltf) {
    var json = gltf.json, found = [], skipped = 0;
    var scene = (json.scenes || [])[json.scene || 0];
    var roots = scene ? scene.nodes : (json.nodes || []).map(function (_, i) { return i; });
    function visit(index, parent) {
      var node = json.nodes[index];
      var local = node.matrix ? node.matrix.slice() : fromTrs(node);
      var world = multiply(parent, local);
      if (node.mesh !== undefined) {
        json.meshes[node.mesh].primitives.forEach(function (p) {
          if ((p.mode === undefined ? TRIANGLES : p.mode) !== TRIANGLES || p.attributes.POSITION === undefined) {
            skipped++;
            return;
          }
          found.push({ primitive: p, matrix: world });
        });
      }
      (node.children || []).forEach(function (child) { visit(child, world); });
    }
    (roots || []).forEach(function (i) { visit(i, identity()); });
    return { primitives: found, skipped: skipped };
  }

  function transformPositions(positions, m) {
    var out = new Float32Array(positions.length);
    for (var i = 0; i < positions.length; i += 3) {
      var x = positions[i], y = positions[i + 1], z = positions[i + 2];
      out[i] = m[0] * x + m[4] * y + m[8] * z + m[12];
      out[i + 1] = m[1] * x + m[5] * y + m[9] * z + m[13];
      out[i + 2] = m[2] * x + m[6] * y + m[10] * z + m[14];
    }
    return out;
  }

  /** A promise of the decoded image (an ImageBitmap, or an <img>) of glTF image `index`. */
  function decodeImage(gltf, index) {
    var image = gltf.json.images[index];
    var blob;
    if (image.bufferView !== undefined) {
      blob = new Blob([bufferViewBytes(gltf, image.bufferView).bytes], { type: image.mimeType || "image/png" });
    } else if (image.uri && image.uri.indexOf("data:") === 0) {
      var comma = image.uri.indexOf(",");
      blob = new Blob([base64Bytes(image.uri.slice(comma + 1))], { type: image.uri.slice(5, image.uri.indexOf(";")) });
    } else {
      return Promise.reject(new Error("image " + index + " is an external file; a GLB from ngpkit embeds it"));
    }
    if (global.createImageBitmap) return global.createImageBitmap(blob); // blobs never taint a WebGL texture
    return new Promise(function (resolve, reject) {
      var img = new Image();
      img.onload = function () { resolve(img); };
      img.onerror = function () { reject(new Error("image " + index + " could not be decoded")); };
      img.src = URL.createObjectURL(blob);
    });
  }

  var VERTEX_SHADER =
    "attribute vec3 position; attribute vec2 uv; uniform mat4 mvp; varying vec2 vUv;\n" +
    "void main() { vUv = uv; gl_Position = mvp * vec4(position, 1.0); }\n";
  var FRAGMENT_SHADER =
    "precision mediump float; uniform sampler2D tex; uniform vec4 factor; uniform float textured; varying vec2 vUv;\n" +
    "void main() { vec4 c = factor * mix(vec4(1.0), texture2D(tex, vUv), textured); gl_FragColor = vec4(c.rgb, 1.0); }\n";

  function compile(gl, type, source) {
    var shader = gl.createShader(type);
    gl.shaderSource(shader, source);
    gl.compileShader(shader);
    if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(shader));
    return shader;
  }

  function program(gl) {
    var p = gl.createProgram();
    gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, VERTEX_SHADER));
    gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT_SHADER));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error("shader program: " + gl.getProgramInfoLog(p));
    return p;
  }

  function isPowerOfTwo(n) { return n > 0 && (n & (n - 1)) === 0; }

  function uploadTexture(gl, image, webgl2) {
    var tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false); // glTF's UV (0, 0) is the image's first row
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, gl.RGBA, gl.UNSIGNED_BYTE, image);
    var mips = webgl2 || (isPowerOfTwo(image.width) && isPowerOfTwo(image.height));
    if (mips) gl.generateMipmap(gl.TEXTURE_2D);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, mips ? gl.LINEAR_MIPMAP_LINEAR : gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    return tex;
  }

  /** GPU buffers of one primitive: positions (moved by its node), UVs, indices, its material. */
  function buildDraw(gl, gltf, item, uintIndices, bounds) {
    var p = item.primitive;
    var positions = transformPositions(readAccessor(gltf, p.attributes.POSITION), item.matrix);
    for (var i = 0; i < positions.length; i += 3) for (var k = 0; k < 3; k++) {
      bounds.min[k] = Math.min(bounds.min[k], positions[i + k]);
      bounds.max[k] = Math.max(bounds.max[k], positions[i + k]);
    }
    var draw = { count: positions.length / 3, position: gl.createBuffer(), uv: null, indices: null, type: null,
                 material: (gltf.json.materials || [])[p.material] || {} };
    gl.bindBuffer(gl.ARRAY_BUFFER, draw.position);
    gl.bufferData(gl.ARRAY_BUFFER, positions, gl.STATIC_DRAW);
    if (p.attributes.TEXCOORD_0 !== undefined) {
      draw.uv = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, draw.uv);
      gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(readAccessor(gltf, p.attributes.TEXCOORD_0)), gl.STATIC_DRAW);
    }
    if (p.indices !== undefined) {
      var indices = readAccessor(gltf, p.indices);
      if (draw.count <= 65536) indices = new Uint16Array(indices); // every WebGL draws 16-bit indices
      else if (!uintIndices) throw new Error("a mesh of " + draw.count + " vertices needs 32-bit indices, which this WebGL lacks");
      else indices = new Uint32Array(indices);
      draw.indices = gl.createBuffer();
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, draw.indices);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, indices, gl.STATIC_DRAW);
      draw.type = indices instanceof Uint16Array ? gl.UNSIGNED_SHORT : gl.UNSIGNED_INT;
      draw.count = indices.length;
    }
    draw.triangles = Math.floor(draw.count / 3);
    return draw;
  }

  function setStatus(canvas, status, state, text) {
    canvas.dataset.state = state;
    if (status) status.textContent = text;
  }

  /** Parse the base64 GLB `data` and draw it in `canvas`; `status` (an element, optional) says
   * what is shown or what went wrong. Returns a promise that settles once the first frame is drawn. */
  function show(canvas, data, status) {
    setStatus(canvas, status, "loading", "loading the mesh ...");
    try {
      if (typeof data !== "string" || !data.length) throw new Error("no mesh data (mesh.glb.js did not load)");
      var gltf = parseGlb(base64Bytes(data));
      var gl = canvas.getContext("webgl2", { antialias: true, preserveDrawingBuffer: true });
      var webgl2 = !!gl;
      gl = gl || canvas.getContext("webgl", { antialias: true, preserveDrawingBuffer: true });
      if (!gl) throw new Error("WebGL is not available in this browser");
      var uintIndices = webgl2 || !!gl.getExtension("OES_element_index_uint");
      var found = collectPrimitives(gltf);
      if (!found.primitives.length) throw new Error("the GLB holds no triangles");
      var bounds = { min: [Infinity, Infinity, Infinity], max: [-Infinity, -Infinity, -Infinity] };
      var draws = found.primitives.map(function (item) { return buildDraw(gl, gltf, item, uintIndices, bounds); });
      var shader = program(gl);
    } catch (err) {
      setStatus(canvas, status, "error", "cannot show the mesh: " + err.message);
      return Promise.resolve(false);
    }
    var textures = {};
    var pending = draws.map(function (d) {
      var pbr = d.material.pbrMetallicRoughness || {};
      if (!pbr.baseColorTexture) return Promise.resolve();
      var source = gltf.json.textures[pbr.baseColorTexture.index].source;
      if (!textures[source]) textures[source] = decodeImage(gltf, source).then(function (img) { return uploadTexture(gl, img, webgl2); });
      return textures[source].then(function (tex) { d.texture = tex; });
    });
    var at = { position: gl.getAttribLocation(shader, "position"), uv: gl.getAttribLocation(shader, "uv"),
               mvp: gl.getUniformLocation(shader, "mvp"), tex: gl.getUniformLocation(shader, "tex"),
               factor: gl.getUniformLocation(shader, "factor"), textured: gl.getUniformLocation(shader, "textured") };
    var centre = [0, 1, 2].map(function (k) { return (bounds.min[k] + bounds.max[k]) / 2; });
    var radius = Math.max(1e-6, 0.5 * Math.sqrt([0, 1, 2].reduce(function (s, k) {
      return s + Math.pow(bounds.max[k] - bounds.min[k], 2); }, 0)));
    var fov = Math.PI / 4;
    var home = { yaw: 0.6, pitch: 0.35, distance: radius / Math.sin(fov / 2) * 0.8 }; // the bounding sphere overstates a box's size
    var view = { yaw: home.yaw, pitch: home.pitch, distance: home.distance };
    var ready = false, queued = false;

    function frame() {
      queued = false;
      var ratio = global.devicePixelRatio || 1;
      var w = Math.max(1, Math.round(canvas.clientWidth * ratio)), h = Math.max(1, Math.round(canvas.clientHeight * ratio));
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
      gl.viewport(0, 0, w, h);
      gl.clearColor(0.17, 0.18, 0.21, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      gl.disable(gl.CULL_FACE); // both sides: a scanned surface may be seen from inside
      var c = Math.cos(view.pitch);
      var eye = [centre[0] + view.distance * c * Math.sin(view.yaw), centre[1] + view.distance * Math.sin(view.pitch),
                 centre[2] + view.distance * c * Math.cos(view.yaw)];
      var near = Math.max(view.distance - 1.5 * radius, view.distance * 1e-3), far = view.distance + 1.5 * radius;
      var mvp = multiply(perspective(fov, w / h, near, far), lookAt(eye, centre, [0, 1, 0]));
      gl.useProgram(shader);
      gl.uniformMatrix4fv(at.mvp, false, new Float32Array(mvp));
      gl.uniform1i(at.tex, 0);
      draws.forEach(function (d) {
        var pbr = d.material.pbrMetallicRoughness || {};
        var factor = pbr.baseColorFactor || [1, 1, 1, 1];
        gl.uniform4f(at.factor, factor[0], factor[1], factor[2], factor[3]);
        gl.uniform1f(at.textured, d.texture && d.uv ? 1 : 0);
        gl.activeTexture(gl.TEXTURE0);
        gl.bindTexture(gl.TEXTURE_2D, d.texture || null);
        gl.bindBuffer(gl.ARRAY_BUFFER, d.position);
        gl.enableVertexAttribArray(at.position);
        gl.vertexAttribPointer(at.position, 3, gl.FLOAT, false, 0, 0);
        if (d.uv && at.uv >= 0) {
          gl.bindBuffer(gl.ARRAY_BUFFER, d.uv);
          gl.enableVertexAttribArray(at.uv);
          gl.vertexAttribPointer(at.uv, 2, gl.FLOAT, false, 0, 0);
        } else if (at.uv >= 0) {
          gl.disableVertexAttribArray(at.uv);
          gl.vertexAttrib2f(at.uv, 0, 0);
        }
        if (d.indices) {
          gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, d.indices);
          gl.drawElements(gl.TRIANGLES, d.count, d.type, 0);
        } else {
          gl.drawArrays(gl.TRIANGLES, 0, d.count);
        }
      });
    }

    function redraw() {
      if (ready && !queued) { queued = true; global.requestAnimationFrame(frame); }
    }

    var drag = null;
    canvas.style.touchAction = "none";
    canvas.addEventListener("pointerdown", function (e) {
      drag = { x: e.clientX, y: e.clientY };
      canvas.setPointerCapture(e.pointerId);
    });
    canvas.addEventListener("pointermove", function (e) {
      if (!drag) return;
      view.yaw -= (e.clientX - drag.x) * 0.01;
      view.pitch = Math.max(-1.5, Math.min(1.5, view.pitch + (e.clientY - drag.y) * 0.01));
      drag = { x: e.clientX, y: e.clientY };
      redraw();
    });
    canvas.addEventListener("pointerup", function () { drag = null; });
    canvas.addEventListener("pointercancel", function () { drag = null; });
    canvas.addEventListener("wheel", function (e) {
      e.preventDefault();
      view.distance = Math.max(radius * 0.05, Math.min(radius * 40, view.distance * Math.exp(e.deltaY * 0.001)));
      redraw();
    }, { passive: false });
    canvas.addEventListener("dblclick", function () {
      view.yaw = home.yaw; view.pitch = home.pitch; view.distance = home.distance;
      redraw();
    });
    global.addEventListener("resize", redraw);

    var triangles = draws.reduce(function (s, d) { return s + d.triangles; }, 0);
    return Promise.all(pending).then(function () {
      ready = true;
      frame();
      var note = found.skipped ? " (" + found.skipped + " non-triangle primitive(s) not shown)" : "";
      setStatus(canvas, status, "drawn", triangles.toLocaleString("en") + " triangles" + note +
                " · drag to orbit, scroll to zoom, double-click to reset");
      return true;
    }, function (err) {
      setStatus(canvas, status, "error", "cannot show the mesh's texture: " + err.message);
      return false;
    });
  }

  global.NgpGlbViewer = { show: show, parseGlb: parseGlb };
})(window);
