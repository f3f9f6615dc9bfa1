"""Self-contained HTML pages: jinja2 templates (exjax/templates), figures inlined as
base64 PNG, no network resource.

Every page has the same frame: the title, one provenance line, the verdict first (what
was found and what "guarantee" means on that page), the sections, the configuration as
a table grouped by topic with units, and the full provenance block. Values are escaped
by the templates; section bodies are trusted HTML made from our own figures and tables.
"""
from __future__ import annotations

import base64
import dataclasses
import io
import math

import jinja2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from markupsafe import Markup, escape  # noqa: E402

_ENV = jinja2.Environment(loader=jinja2.PackageLoader("exjax", "templates"),
                          autoescape=jinja2.select_autoescape(("html",)), undefined=jinja2.StrictUndefined,
                          trim_blocks=True, lstrip_blocks=True)

PAPER_DEG = dict(boom=0.1, stick=0.2, bucket=1.0)  # the paper's accuracy claims (section 5)
PAPER_DIG_CM = 1.2

GUARANTEE_MEANING = (
    "'Guarantee' on this page means the set-membership guarantee of the paper's estimator and min-max "
    "correction: the true state stays inside its information set, every disturbance inside Omega_eta, the "
    "realised cost below its bound and (two-rate) |e|, |e_dot| inside the a-priori tube, as long as the "
    "premises listed with the verdict hold. It is not the paper's accuracy claim (boom / stick / bucket "
    "below 0.1 / 0.2 / 1 deg, digging error below 1.2 cm), which is judged on its own line.")


@dataclasses.dataclass
class Verdict:
    """The first thing on every page. status: held | violated | unclaimed | info."""
    headline: str
    status: str = "info"
    details: list = dataclasses.field(default_factory=list)
    checks: list = dataclasses.field(default_factory=list)
    meaning: str = ""


@dataclasses.dataclass
class Section:
    """A heading and its body: trusted HTML (our own figures, tables, and text whose
    values are numbers or escaped)."""
    heading: str
    body: str


def fig_to_img(fig, alt="figure") -> str:
    """An <img> tag (trusted HTML) with the figure as an inline PNG; closes the figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return str(Markup('<img alt="{}" src="data:image/png;base64,{}">').format(alt, data))


def table(rows, header, caption=None) -> str:
    """A table (trusted HTML) from rows of cells, which the template escapes. A cell starting
    "VIOLATED" or "NOT" is drawn red."""
    return _ENV.get_template("table.html").render(rows=rows, header=header, caption=caption)


def paper_accuracy(max_deg: dict, dig_cm: float, where="worst of the random samples") -> str:
    """One line: the paper's accuracy claim against what was measured."""
    met = all(max_deg[j] <= PAPER_DEG[j] for j in PAPER_DEG) and dig_cm <= PAPER_DIG_CM
    return (f"Paper's accuracy claim (boom / stick / bucket <= 0.1 / 0.2 / 1 deg, digging <= 1.2 cm): "
            f"{'met' if met else 'NOT met'}; {where}: "
            + " / ".join(f"{max_deg[j]:.3g}" for j in PAPER_DEG) + f" deg, {dig_cm:.3g} cm.")


def _fmt_value(v):
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt_value(x) for x in v)
    if isinstance(v, float):
        return "off (inf)" if math.isinf(v) else f"{v:g}"
    return str(v)


def config_table(config: dict):
    """The configuration (a Config as a dict) grouped by topic with units (exjax.config_fields.FIELD_INFO)."""
    from exjax.config_fields import FIELD_INFO

    groups = {}
    for key, value in config.items():
        group, unit, meaning = FIELD_INFO.get(key, ("other", "", ""))
        groups.setdefault(group, []).append((key, _fmt_value(value), unit, meaning))
    order = list(dict.fromkeys(g for g, _, _ in FIELD_INFO.values()))
    return [(g, groups[g]) for g in order + ["other"] if g in groups]


def provenance_line(p: dict) -> str:
    bits = [p.get("date", "date not recorded")]
    if "exjax_version" in p:
        c = p.get("git_commit") or ""
        bits.append(f"exjax {p['exjax_version']}" + (f" (commit {c[:12]}" + (", with uncommitted changes" if c.endswith(
            "-dirty") else "") + ")" if c else ""))
    if p.get("config_file"):
        bits.append(f"config {p['config_file']}")
    if p.get("seed") is not None:
        bits.append(f"seed {p['seed']}")
    if p.get("devices"):
        bits.append(p["devices"])
    return " · ".join(str(b) for b in bits)


def page(title: str, sections, verdict: Verdict | None = None, provenance: dict | None = None,
         config: dict | None = None) -> str:
    """The whole page. sections: Section objects or (heading, html) pairs."""
    secs = [Section(s.heading, Markup(s.body)) if isinstance(s, Section) else Section(s[0], Markup(s[1]))
            for s in sections]
    return _ENV.get_template("page.html").render(
        title=title, sections=secs, verdict=verdict, provenance=provenance,
        config=config_table(config) if config else None, provenance_line=provenance_line)


__all__ = ["GUARANTEE_MEANING", "Markup", "Section", "Verdict", "config_table", "escape", "fig_to_img", "page",
           "paper_accuracy", "plt", "table"]
