#!/usr/bin/env python3
"""Writes small seed corpora for the fuzz targets from the project's own files (run from the
repository root: python3 fuzz/make_seeds.py). Run a target over them: cargo +nightly fuzz run wav fuzz/corpus/wav fuzz/seeds/wav."""
import json, os, struct, subprocess, zipfile

root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
out = os.path.join(root, "fuzz", "seeds")

def put(target, name, data):
    d = os.path.join(out, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)

# WAV: a tenth of a second of a bundled line in the formats hound reads.
line = os.path.join(root, "assets", "lines", "greeting.wav")
for name, args in [("s16_22k_mono", ["-b", "16"]), ("s24_48k_stereo", ["-b", "24", "-r", "48000", "-c", "2"]),
                   ("f32_16k", ["-e", "floating-point", "-b", "32", "-r", "16000"]), ("u8_8k", ["-b", "8", "-r", "8000"])]:
    tmp = "/tmp/seed.wav"
    subprocess.run(["sox", line] + args + [tmp, "trim", "0.5", "0.1"], check=True)
    put("wav", name + ".wav", open(tmp, "rb").read())
data = open(os.path.join(out, "wav", "s16_22k_mono.wav"), "rb").read()
streamed = bytearray(data)
streamed[4:8] = struct.pack("<I", 0xFFFFFFFF)
at = streamed.find(b"data") + 4
streamed[at:at + 4] = struct.pack("<I", 0xFFFFFFF0)
put("wav", "streaming_header.wav", bytes(streamed))

# BVH: the head of a baked clip's hierarchy with two frames, and a two-joint file.
good = ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        " JOINT Spine\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\n"
        "MOTION\nFrames: 2\nFrame Time: 0.05\n0 1 2 3 4 5 6 7 8\n0 1 2 3 4 5 6 7 8\n")
put("bvh", "two_joints.bvh", good.encode())
baked = os.path.join(root, "assets", "bake", "lines", "greeting.bvh")
if os.path.exists(baked):
    text = open(baked).read()
    head, motion = text.split("MOTION\n", 1)
    rows = motion.splitlines()
    put("bvh", "baked_head.bvh", (head + "MOTION\nFrames: 2\n" + rows[1] + "\n" + rows[2] + "\n" + rows[3] + "\n").encode())

# safetensors: two small tensors, and the header layout our checkpoints use.
def safetensors(tensors):
    header, blob = {}, b""
    for name, (shape, values) in tensors.items():
        raw = struct.pack("<%df" % len(values), *values)
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [len(blob), len(blob) + len(raw)]}
        blob += raw
    h = json.dumps(header).encode()
    return struct.pack("<Q", len(h)) + h + blob
put("safetensors", "two.safetensors", safetensors({"a.weight": ([2, 3], [0.5] * 6), "a.bias": ([3], [0.1, 0.2, 0.3])}))
demo = open(os.path.join(root, "assets", "demo", "persona_gestor_demo.safetensors"), "rb").read()
n = struct.unpack("<Q", demo[:8])[0]
hdr = json.loads(demo[8:8 + n])
small = {k: (v["shape"], [0.0] * eval("*".join(map(str, v["shape"])) or "1")) for k, v in list(hdr.items())[:6] if k != "__metadata__" and len(v["shape"]) and eval("*".join(map(str, v["shape"]))) <= 512}
put("safetensors", "demo_names.safetensors", safetensors(small))

# torch.save zip (pickle protocol 2), as the model crate's released_import test writes one.
def pickle_ckpt(tensors):
    p = bytearray(b"\x80\x02}(")
    def uni(s):
        b = s.encode(); p.extend(b"X" + struct.pack("<I", len(b)) + b)
    def num(v): p.extend(b"J" + struct.pack("<i", v))
    def glob(m, n): p.extend(b"c" + f"{m}\n{n}\n".encode())
    def tup(items):
        p.extend(b"("); [num(v) for v in items]; p.extend(b"t")
    def odict(): glob("collections", "OrderedDict"); p.extend(b")R")
    uni("state_dict"); odict(); p.extend(b"(")
    storages = []
    for i, (name, (shape, values)) in enumerate(tensors.items()):
        uni(name); glob("torch._utils", "_rebuild_tensor_v2"); p.extend(b"(")
        p.extend(b"("); uni("storage"); glob("torch", "FloatStorage"); uni(str(i)); uni("cpu"); num(len(values)); p.extend(b"tQ")
        num(0); tup(shape)
        tup([eval("*".join(map(str, shape[d + 1:])) or "1") for d in range(len(shape))])
        p.extend(b"\x89"); odict(); p.extend(b"tR")
        storages.append((str(i), struct.pack("<%df" % len(values), *values)))
    p.extend(b"u"); uni("epoch"); num(7); p.extend(b"u.")
    path = "/tmp/seed.ckpt"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", bytes(p))
        z.writestr("archive/byteorder", b"little")
        for k, b in storages:
            z.writestr(f"archive/data/{k}", b)
        z.writestr("archive/version", b"3\n")
    return open(path, "rb").read()
put("torch", "lightning.ckpt", pickle_ckpt({"model.w": ([2, 2], [1.0, 2.0, 3.0, 4.0]), "model.b": ([2], [0.5, -0.5])}))

# JSON: the demo's pipeline, config and a bake manifest.
for name in ["persona_gestor_demo.pipeline.json", "persona_gestor_demo.json"]:
    put("json", name, open(os.path.join(root, "assets", "demo", name), "rb").read())
manifest = os.path.join(root, "assets", "bake", "manifest.json")
if os.path.exists(manifest):
    m = json.load(open(manifest))
    m["lines"] = m["lines"][:1]
    put("json", "bake_manifest.json", json.dumps(m).encode())
