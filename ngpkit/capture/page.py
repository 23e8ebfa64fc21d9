"""DIR/index.html of `ngp capture`: one page that opens from the file system with no network.

It shows the video (a <video> of the local MP4), the metrics (held-out PSNR / SSIM / LPIPS,
steps, minutes), the held-out comparisons (ground truth | render | depth, the images `ngp eval`
wrote under DIR/eval) and a 3D view of the textured GLB, drawn by ngpkit's own WebGL viewer
(`glb_viewer.js`, a data file of this package, copied beside the page). Browsers refuse fetch()
of file:// URLs, so the GLB reaches the viewer as base64 text in a script data file
(`mesh.glb.js`, `window.NGP_GLB = "..."`); images and the video load through plain src
attributes, which file:// pages may use. Every file is written to a temporary and renamed.
"""

from __future__ import annotations

import base64
import html
from importlib import resources
from pathlib import Path
from typing import Any

from ngpkit.runio import atomic_write_text

VIEWER = "glb_viewer.js"
MESH_DATA = "mesh.glb.js"
PAGE = "index.html"

STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; margin: 0 auto; max-width: 1100px; padding: 1em 1.5em; color: #222; }
h1 { margin-bottom: 0.2em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ddd; }
.note { color: #555; } table { border-collapse: collapse; margin: 0.5em 0; }
td, th { border: 1px solid #ddd; padding: 0.25em 0.7em; text-align: right; } th { background: #f4f4f4; }
td:first-child, th:first-child { text-align: left; }
video, canvas { max-width: 100%; background: #2b2e35; display: block; }
canvas { width: 100%; height: 520px; cursor: grab; }
figure { margin: 0.8em 0; } figure img { width: 32%; margin-right: 1%; image-rendering: auto; vertical-align: top; }
figcaption { color: #555; font-size: 13px; }
"""


def esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def fmt(value: Any, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def write_viewer_files(folder: Path, glb: Path) -> list[Path]:
    """Copy the viewer beside the page and write the GLB as base64 in `mesh.glb.js`."""
    folder = Path(folder)
    script = resources.files("ngpkit.capture").joinpath(VIEWER).read_text(encoding="utf-8")
    atomic_write_text(folder / VIEWER, script)
    encoded = base64.b64encode(Path(glb).read_bytes()).decode("ascii")
    atomic_write_text(folder / MESH_DATA, f'window.NGP_GLB = "{encoded}";\n')
    return [folder / VIEWER, folder / MESH_DATA]


def mesh_section(glb_name: str, caption: str) -> str:
    """The 3D view: the canvas, its status line, the data file, the viewer and its start."""
    return f"""<section id="mesh-section">
<h2>Textured mesh</h2>
<canvas id="mesh-view" width="960" height="520"></canvas>
<p id="mesh-status" class="note">the 3D view needs JavaScript and WebGL</p>
<p class="note"><a id="mesh-file" href="{esc(glb_name)}" download>{esc(glb_name)}</a>: {esc(caption)}</p>
<script src="{MESH_DATA}"></script>
<script src="{VIEWER}"></script>
<script>NgpGlbViewer.show(document.getElementById("mesh-view"), window.NGP_GLB, document.getElementById("mesh-status"));</script>
</section>"""


def page(title: str, sections: list[str]) -> str:
    body = "\n".join(sections)
    return (f'<!doctype html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{esc(title)}</title>\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n<style>{STYLE}</style>\n'
            f"</head>\n<body>\n{body}\n</body>\n</html>\n")


def write_mesh_page(folder: Path, glb: Path, caption: str = "") -> Path:
    """A page with the 3D view of `glb` alone (FOLDER/index.html beside its viewer files); the
    GLB check (scripts/glb_browser_check.py) opens it."""
    folder = Path(folder)
    write_viewer_files(folder, glb)
    atomic_write_text(folder / PAGE, page(Path(glb).name, [mesh_section(Path(glb).name, caption)]))
    return folder / PAGE


def video_section(video: dict | None) -> str:
    if not video:
        return '<section id="video-section"><h2>Video</h2><p class="note">no video</p></section>'
    return f"""<section id="video-section">
<h2>Novel views</h2>
<video id="video" src="{esc(video['file'])}" width="{video['width']}" height="{video['height']}" controls loop muted
 autoplay playsinline></video>
<p class="note">{esc(video['path'])} path: {video['frames']} frames of {video['width']}x{video['height']} at
{fmt(video['fps'], 0)} fps ({esc(video['cameras'])} re-renders it with <code>ngp render --path file</code>)</p>
</section>"""


def metrics_section(train: dict, evaluation: dict | None, stages: list[tuple[str, float | None]],
                    total_seconds: float) -> str:
    if evaluation:
        mean = evaluation["mean"]
        held = (f"mean over {evaluation['views']} held-out views ({esc(evaluation['label'])} split), full "
                "resolution")
        quality = "".join(f"<tr><td>{name}</td><td>{fmt(mean.get(key), digits)}</td></tr>"
                          for name, key, digits in (("PSNR (dB)", "psnr", 2), ("SSIM", "ssim", 4),
                                                    ("LPIPS (AlexNet)", "lpips", 4)))
    else:
        held = "the scene holds no views out: no held-out figures"
        quality = "".join(f"<tr><td>{name}</td><td>n/a</td></tr>" for name in ("PSNR (dB)", "SSIM", "LPIPS (AlexNet)"))
    rows = (quality + f"<tr><td>training steps</td><td>{train.get('step', 'n/a'):,}</td></tr>"
            f"<tr><td>training minutes (wall)</td><td>{fmt(train.get('wall_seconds', 0.0) / 60.0)}</td></tr>"
            f"<tr><td>capture minutes (all stages)</td><td>{fmt(total_seconds / 60.0)}</td></tr>")
    timing = "".join(f"<tr><td>{esc(name)}</td><td>{'skipped' if s is None else fmt(s / 60.0)}</td></tr>"
                     for name, s in stages)
    return f"""<section id="metrics-section">
<h2>Metrics</h2>
<p class="note">{held}</p>
<table id="metrics"><tr><th>figure</th><th>value</th></tr>{rows}</table>
<table id="stage-times"><tr><th>stage</th><th>minutes</th></tr>{timing}</table>
</section>"""


def comparisons_section(evaluation: dict | None) -> str:
    if not evaluation:
        return ('<section id="comparisons"><h2>Held-out views</h2><p class="note">the scene holds no views out'
                "</p></section>")
    figures = []
    for view in evaluation["views_scored"]:
        stem = view["name"].replace("/", "_")
        images = "".join(f'<img src="{esc(evaluation["folder"])}/{esc(stem)}{suffix}.png" alt="{esc(alt)}">'
                         for suffix, alt in (("_gt", "ground truth"), ("", "render"), ("_depth", "depth")))
        figures.append(f"<figure>{images}<figcaption>{esc(view['name'])}: ground truth | render | depth; PSNR "
                       f"{fmt(view.get('psnr'))} dB, SSIM {fmt(view.get('ssim'), 4)}, LPIPS "
                       f"{fmt(view.get('lpips'), 4)}</figcaption></figure>")
    return f'<section id="comparisons">\n<h2>Held-out views</h2>\n{"".join(figures)}\n</section>'


def write_index(folder: Path, title: str, summary: str, train: dict, evaluation: dict | None, video: dict | None,
                mesh: dict, stages: list[tuple[str, float | None]], total_seconds: float) -> list[Path]:
    """DIR/index.html with its viewer files; returns the files written."""
    folder = Path(folder)
    files = write_viewer_files(folder, folder / mesh["file"])
    caption = f"{mesh['faces']:,} faces, a {mesh['texture_size']}x{mesh['texture_size']} texture, +Y up"
    header = f'<header><h1>{esc(title)}</h1><p class="note">{esc(summary)}</p></header>'
    sections = [header, video_section(video), metrics_section(train, evaluation, stages, total_seconds),
                comparisons_section(evaluation), mesh_section(mesh["file"], caption)]
    atomic_write_text(folder / PAGE, page(f"{title} (ngp capture)", sections))
    return [folder / PAGE, *files]
