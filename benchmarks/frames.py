"""Frame access benchmark: `python -m benchmarks.frames [--frames 300]`.

Builds a 1920x1208 recording in a temporary folder (the real NAPLab rig): the same frames as a JPEG folder
(C1_front60Single/), as an mp4v video (C2_tricam60.mp4, what this OpenCV build can encode) and, when ffmpeg is
installed (.ci/run installs it), as a true raw H.264 Annex-B stream like DriveWorks writes (C4_rearCam.h264,
libx264, GOP 30, B-frames on; geoloc.annexb.write_stream). Then it measures, for each
source through geoloc.frames, random access (`image(i)` at random indices, p50/p95 ms), `jpeg_bytes(i)` and
sequential reading (fps); for videos before the JPEG frame cache exists (decoding the video directly), how long
the cache takes to build, and after. Reference in the same run: cv2.imdecode of the same JPEG bytes from memory
(no file, no bookkeeping) and, for videos, cv2.VideoCapture reading sequentially and seeking. Ratios are ours /
reference. "cold" reads drop each file from the page cache first (posix_fadvise DONTNEED).

Targets (stepping feels instant): random access < 30 ms, sequential >= 30 fps, at 1920x1208 on this 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from geoloc.annexb import ffmpeg_path, write_stream
from geoloc.frames import JpegFolderSource, VideoSource
from geoloc.recording import open_recording, write_frames_csv

RIG = Path(__file__).resolve().parents[2] / "shared/reference/rigs/naplab_ntnu_nobadcam_rig.json"
W, H = 1920, 1208
T0 = 1_700_000_000_000_000
DT = 33_333
RANDOM_N = 200


def scene(n: int, seed: int = 0):
    """Frames with road-like texture (smoothed noise, a sky gradient) moving a little each frame, and the frame
    number as 12 black/white blocks along the top, so JPEG sizes and decode times are realistic-ish."""
    rng = np.random.default_rng(seed)
    tex = cv2.resize(rng.integers(0, 255, (H // 6, W // 3, 3), dtype=np.uint8), (2 * W, H),
                     interpolation=cv2.INTER_CUBIC)
    fine = rng.integers(-5, 5, (H, 2 * W, 3))
    base = np.clip(tex.astype(np.int16) + fine, 0, 255).astype(np.uint8)
    sky = np.linspace(230, 150, H // 3, dtype=np.float32)[:, None, None] * np.array([1.0, 0.95, 0.8])
    base[: H // 3] = np.clip(0.3 * base[: H // 3] + 0.7 * sky, 0, 255).astype(np.uint8)
    for i in range(n):
        x = (i * 9) % W
        img = np.ascontiguousarray(base[:, x : x + W])
        for b in range(12):
            img[:48, b * 96 : (b + 1) * 96] = 255 if (i >> b) & 1 else 0
        yield img


def read_code(img) -> int:
    return sum((1 if img[24, b * 96 + 48].mean() > 127 else 0) << b for b in range(12))


def drop_cache(path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def timed(fn, items):
    out = []
    for it in items:
        t = time.perf_counter()
        fn(it)
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def pct(ms):
    return f"{np.percentile(ms, 50):6.1f} / {np.percentile(ms, 95):6.1f}"


def build(root: Path, n: int) -> dict:
    """Write the recording; returns the encoders' notes."""
    root.mkdir(parents=True)
    shutil.copyfile(RIG, root / "rig.json")
    from geoloc.geodesy import latlon_from_enu
    from geoloc.track import Track, write_track

    t = T0 - 1_000_000 + np.arange(int((n * DT) / 200_000) + 12) * 200_000
    d = 10.0 * (t - t[0]) * 1e-6
    lat, lon = latlon_from_enu(63.43, 10.39, 0 * d, d)
    write_track(Track.from_arrays(t, lat, lon, heading_deg=np.zeros(t.size)), root / "track.csv")
    cams = root / "cameras"
    jdir = cams / "C1_front60Single"
    jdir.mkdir(parents=True)
    vw = cv2.VideoWriter(str(cams / "C2_tricam60.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (W, H))
    sizes = []
    for i, img in enumerate(scene(n)):
        buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
        sizes.append(len(buf))
        (jdir / f"{i:06d}.jpg").write_bytes(buf)
        vw.write(img)
    vw.release()
    if ffmpeg_path() is None:
        h264_note = "raw H.264 skipped (no ffmpeg: apt-get install ffmpeg)"
    else:
        write_stream(cams / "C4_rearCam.h264", scene(n), W, H, bframes=3, gop=30)
        mb = (cams / "C4_rearCam.h264").stat().st_size / n / 1024
        h264_note = f"raw H.264 by ffmpeg/libx264, GOP 30, B-frames, {mb:.0f} KB/frame"
    write_frames_csv(jdir, T0 + np.arange(n) * DT, [f"{i:06d}.jpg" for i in range(n)])
    ts = "".join(f"{i} {T0 + i * DT}\n" for i in range(n))
    for v in cams.glob("*.*"):
        if v.suffix in (".mp4", ".h264"):
            (cams / (v.name + ".timestamps")).write_text(ts)
    return {"jpeg_kb": np.mean(sizes) / 1024, "h264": h264_note}


def bench_jpeg(folder: Path, n: int, rng) -> list[tuple]:
    rows = []
    idx = rng.integers(0, n, RANDOM_N)
    blobs = [(folder / f"{i:06d}.jpg").read_bytes() for i in range(n)]
    ref = timed(lambda i: cv2.imdecode(np.frombuffer(blobs[i], np.uint8), cv2.IMREAD_COLOR), idx)
    src = JpegFolderSource(folder, lru_size=1)
    ok = all(read_code(src.image(int(i))) == i for i in idx[:20])
    src = JpegFolderSource(folder, lru_size=1)
    warm = timed(lambda i: src.image(int(i)), idx)
    jb = timed(lambda i: src.jpeg_bytes(int(i)), idx)

    def cold_read(i):
        src._lru.clear()
        src.image(int(i))

    cold_idx = idx[:60]
    cold = []
    for i in cold_idx:
        drop_cache(folder / f"{i:06d}.jpg")
        cold.append(timed(cold_read, [i])[0])
    cold = np.array(cold)
    src = JpegFolderSource(folder, lru_size=1)
    t = time.perf_counter()
    for i in range(n):
        src.image(i)
    seq = n / (time.perf_counter() - t)
    ref_fps = 1000.0 / np.mean(ref)
    rows.append(("JPEG folder", "reference: cv2.imdecode from memory", pct(ref), "", f"{ref_fps:6.0f}", ""))
    rows.append(("JPEG folder", "image(i), page cache warm", pct(warm), f"{np.median(warm) / np.median(ref):.2f}",
                 f"{seq:6.0f}", f"{seq / ref_fps:.2f}"))
    rows.append(("JPEG folder", "image(i), cold (file evicted)", pct(cold), f"{np.median(cold) / np.median(ref):.2f}",
                 "", ""))
    rows.append(("JPEG folder", "jpeg_bytes(i) (stored bytes)", pct(jb), "", "", ""))
    return rows, ok


def bench_video(video: Path, n: int, rng, label: str) -> tuple[list[tuple], bool, float]:
    rows = []
    idx = rng.integers(0, n, RANDOM_N)
    # reference: OpenCV alone
    cap = cv2.VideoCapture(str(video))
    t = time.perf_counter()
    k = 0
    while cap.read()[0]:
        k += 1
    ref_fps = k / (time.perf_counter() - t)
    cap.release()
    container = VideoSource(video, cache="off").container
    if container:
        cap = cv2.VideoCapture(str(video))

        def seek(i):
            cap.set(cv2.CAP_PROP_POS_FRAMES, int(i))
            cap.read()

        ref_seek = timed(seek, idx[:40])
        cap.release()
        rows.append((label, "reference: cv2 seek + read", pct(ref_seek), "", f"{ref_fps:6.0f}", ""))
    else:
        rows.append((label, "reference: cv2 read (cannot seek raw H.264)", "", "", f"{ref_fps:6.0f}", ""))
    # before the cache: decoding the video directly
    src = VideoSource(video, cache="off", lru_size=1)
    few = idx[:15]
    direct = timed(lambda i: src.image(int(i)), few)
    ok = True
    src = VideoSource(video, cache="off", lru_size=1)
    t = time.perf_counter()
    for i in range(n):
        img = src.image(i)
        ok &= i % 50 != 0 or read_code(img) == i
    seq_direct = n / (time.perf_counter() - t)
    rows.append((label, "image(i), no cache yet (direct decode)", pct(direct), "", f"{seq_direct:6.0f}",
                 f"{seq_direct / ref_fps:.2f}"))
    # the cache
    t = time.perf_counter()
    src.build_cache()
    build_s = time.perf_counter() - t
    src.close()
    src = VideoSource(video, cache="off", lru_size=1)
    assert src.cached
    ok &= all(read_code(src.image(int(i))) == i for i in idx[:20])
    src = VideoSource(video, cache="off", lru_size=1)
    cached = timed(lambda i: src.image(int(i)), idx)
    t = time.perf_counter()
    for i in range(n):
        src.image(i)
    seq = n / (time.perf_counter() - t)
    rows.append((label, f"frame cache build: {build_s:.1f} s ({n / build_s:.0f} fps)", "", "", "", ""))
    rows.append((label, "image(i), frame cache", pct(cached), "", f"{seq:6.0f}", f"{seq / ref_fps:.2f}"))
    return rows, ok, build_s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--keep", help="build the recording here and keep it")
    args = ap.parse_args(argv)
    n = args.frames
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="geoloc-bench-frames-"))
    root = tmp / "rec" if not args.keep else tmp
    try:
        t = time.perf_counter()
        notes = build(root, n)
        print(f"built {n} frames of {W}x{H} in {time.perf_counter() - t:.1f} s (JPEG q90, mean "
              f"{notes['jpeg_kb']:.0f} KB; {notes['h264']}); {os.cpu_count()} CPU(s), OpenCV {cv2.__version__}, "
              f"{cv2.getNumThreads()} threads")
        opens = []
        for _ in range(2):
            t = time.perf_counter()
            rec = open_recording(root, cache="off")
            opens.append((time.perf_counter() - t) * 1e3)
            rec.close()
        print(f"open_recording: {opens[0]:.0f} ms first (includes importing geoloc.rig, scipy, ...), "
              f"{opens[1]:.0f} ms again; cameras {list(rec.cameras)}")
        rng = np.random.default_rng(1)
        rows, ok = bench_jpeg(root / "cameras" / "C1_front60Single", n, rng)
        for name, label in (("C2_tricam60.mp4", "mp4v video"), ("C4_rearCam.h264", "raw H.264")):
            v = root / "cameras" / name
            if v.is_file():
                r, ok2, _ = bench_video(v, n, rng, label)
                rows += r
                ok &= ok2
        head = ("source", "what", "random p50 / p95 ms", "x ref", "seq fps", "x ref")
        widths = [max(len(str(r[k])) for r in rows + [head]) for k in range(len(head))]
        line = "  ".join(f"{{:<{w}}}" for w in widths)
        print()
        print(line.format(*head))
        print(line.format(*["-" * w for w in widths]))
        for r in rows:
            print(line.format(*r))
        print(f"\nframes read back by their drawn numbers: {'all correct' if ok else 'MISMATCH'}")
        print("targets: random access < 30 ms, sequential >= 30 fps")
        return 0 if ok else 1
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
