"""Screenshots of generated pages in headless Chromium, for the README and docs.

    python -m studies.screenshots NAME=PAGE [NAME=PAGE ...] [--out docs/screenshots] [--height 2200]

PAGE is a report.html / index.html (or the folder holding one). Each shot is the top
HEIGHT CSS pixels of the page at 1280 px width, saved as OUT/NAME.png; before it is
taken the page is checked as the browser test checks it (every image decodes, no console
error, the verdict on the first screen), and a page that fails is named, not shot.
"""
from __future__ import annotations

import pathlib

from studies._cli import CliError, Parser, run_cli


def page_of(text):
    name, sep, where = text.partition("=")
    if not sep or not name or not where:
        raise CliError(f"expected NAME=PAGE, got {text!r}")
    p = pathlib.Path(where)
    if p.is_dir():
        p = next((p / f for f in ("report.html", "index.html") if (p / f).exists()), p / "report.html")
    if not p.is_file():
        raise CliError(f"{name}: no page at {p}")
    return name, p


def main(argv=None):
    from studies import _browser

    ap = Parser(prog="python -m studies.screenshots", description=__doc__.splitlines()[0])
    ap.add_argument("pages", nargs="+", help="NAME=PAGE pairs (a page or its folder)")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("docs/screenshots"), help="output folder")
    ap.add_argument("--height", type=int, default=2200, help="CSS pixels from the top of each page")
    args = ap.parse_args(argv)
    if args.height < 300:
        raise CliError(f"--height must be at least 300, got {args.height}")
    pages = [page_of(t) for t in args.pages]
    bad = []
    try:
        with _browser.browser() as drv:
            for name, p in pages:
                f = _browser.inspect(drv, p)
                problems = _browser.problems(f)
                if problems:
                    bad.append(f"{name}: " + "; ".join(problems))
                    continue
                png = args.out / f"{name}.png"
                _browser.screenshot(drv, p, png, args.height)
                drv.set_window_size(1280, 900)
                print(f"[screenshots] {png} ({f['verdict_headline']})")
    except _browser.BrowserUnavailable as e:
        raise CliError(str(e)) from None
    if bad:
        raise CliError("pages not shot: " + " | ".join(bad))
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
