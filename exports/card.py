"""The dataset card of an export: `README.md`, `CITATION.cff` and `croissant.json`.

`README.md` opens with YAML front matter whose `configs` name every table of the export, so that
`datasets.load_dataset(<export dir>)` loads each one (`name=` picks it), then a datasheet (how the data
was collected, by whom, with which instructions, what to watch for). `CITATION.cff` names the paper of
the original dataset, so that a user of ours cites it. `croissant.json` (Croissant 1.0 JSON-LD)
lists every file with its sha256 and describes the votes table field by field.

The card is written from the export's provenance (exports/manifest.py) before the manifest, which
then lists its sha256 like any file; it holds no time of its own, so the same data gives the same card.
A table whose release file nests its rows too deep for a loader (COCO-a's levels) gets a flat copy
(`cocoa_annotations.jsonl`): the release file itself is never changed.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from exports._io import sha256_file
from exports.votes import VOTE_FIELDS

README = "README.md"
CITATION = "CITATION.cff"
CROISSANT = "croissant.json"
CARD_FILES = (README, CITATION, CROISSANT)
COCOA_FLAT = "cocoa_annotations.jsonl"


@dataclass(frozen=True)
class Table:
    """One `configs` entry: a name, its file and, for a file that is one JSON object, the key of its rows."""

    name: str
    file: str
    field: str | None = None


# JSON lines, not parquet: HF `datasets` loads every config of a folder with one builder, and the
# release files are JSON.
VOTES_TABLE = Table("votes", "votes.jsonl")
#: The tables of each format, the first one the default (the votes table is in every export).
TABLES: dict[str, tuple[Table, ...]] = {
    "cocoa": (Table("annotations", COCOA_FLAT), Table("interactions", "interactions.json", "subjects")),
    "lsp_relative": (Table("images", "relative_depth_lsp_v1.json", "images"),),
    "co_lsp": (Table("annotations", "CO_LSP_train2016.json", "annotations"),),
    "cmdp": (Table("subjects", "cmdp.json", "subjects"), Table("reorder", "cmdp.json", "reorder")),
    "coco_keypoints": (Table("annotations", "person_keypoints.json", "annotations"),
                       Table("images", "person_keypoints.json", "images")),
    "votes": (),
}

#: The paper to cite for the dataset a format reproduces (CITATION.cff's preferred-citation).
ORIGINAL_DATASETS: dict[str, dict[str, Any]] = {
    "cocoa": {"title": "Describing Common Human Visual Actions in Images", "year": 2015,
              "collection-title": "British Machine Vision Conference (BMVC)",
              "authors": [("Matteo Ruggero", "Ronchi"), ("Pietro", "Perona")]},
    "lsp_relative": {"title": "It's all Relative: Monocular 3D Human Pose Estimation from Weakly Supervised Data",
                     "year": 2018, "collection-title": "British Machine Vision Conference (BMVC)",
                     "authors": [("Matteo Ruggero", "Ronchi"), ("Oisin", "Mac Aodha"), ("Robert", "Eng"),
                                 ("Pietro", "Perona")]},
    "co_lsp": {"title": "A Rotation Invariant Latent Factor Model for Moveme Discovery from Static Poses",
               "year": 2016, "collection-title": "IEEE International Conference on Data Mining (ICDM)",
               "authors": [("Matteo Ruggero", "Ronchi"), ("Joon Sik", "Kim"), ("Yisong", "Yue")]},
    "cmdp": {"title": "Distance Estimation of an Unknown Person from a Portrait", "year": 2014,
             "collection-title": "European Conference on Computer Vision (ECCV)",
             "authors": [("Xavier P.", "Burgos-Artizzu"), ("Matteo Ruggero", "Ronchi"), ("Pietro", "Perona")]},
    "coco_keypoints": {"title": "Microsoft COCO: Common Objects in Context", "year": 2014,
                       "collection-title": "European Conference on Computer Vision (ECCV)",
                       "authors": [("Tsung-Yi", "Lin"), ("Michael", "Maire"), ("Serge", "Belongie"),
                                   ("James", "Hays"), ("Pietro", "Perona"), ("Deva", "Ramanan"),
                                   ("Piotr", "Dollár"), ("C. Lawrence", "Zitnick")]},
}

CROISSANT_CONTEXT: dict[str, Any] = {
    "@language": "en", "@vocab": "https://schema.org/", "citeAs": "cr:citeAs", "column": "cr:column",
    "conformsTo": "dct:conformsTo", "cr": "http://mlcommons.org/croissant/", "rai": "http://mlcommons.org/croissant/RAI/",
    "data": {"@id": "cr:data", "@type": "@json"}, "dataType": {"@id": "cr:dataType", "@type": "@vocab"},
    "dct": "http://purl.org/dc/terms/", "examples": {"@id": "cr:examples", "@type": "@json"},
    "extract": "cr:extract", "field": "cr:field", "fileProperty": "cr:fileProperty", "fileObject": "cr:fileObject",
    "fileSet": "cr:fileSet", "format": "cr:format", "includes": "cr:includes", "isLiveDataset": "cr:isLiveDataset",
    "jsonPath": "cr:jsonPath", "key": "cr:key", "md5": "cr:md5", "parentField": "cr:parentField", "path": "cr:path",
    "recordSet": "cr:recordSet", "references": "cr:references", "regex": "cr:regex", "repeated": "cr:repeated",
    "replace": "cr:replace", "sc": "https://schema.org/", "separator": "cr:separator", "source": "cr:source",
    "subField": "cr:subField", "transform": "cr:transform",
}
_CROISSANT_TYPES = {"int": "sc:Integer", "float": "sc:Float", "bool": "sc:Boolean", "str": "sc:Text"}
_INTEGER_VOTE_FIELDS = frozenset({"project_id", "task_id", "active_ms"})
#: votes.csv's vote columns (exports/votes.py) and their Croissant types; the rest, the answer's JSON
#: included, are text.
VOTE_CSV_TYPES = {name: "int" if name in _INTEGER_VOTE_FIELDS else "str" for name in VOTE_FIELDS}
_ENCODING = {".json": "application/json", ".jsonl": "application/jsonlines", ".csv": "text/csv",
             ".parquet": "application/x-parquet", ".mat": "application/x-matlab-data", ".md": "text/markdown"}


def _q(value: Any) -> str:
    """A YAML scalar: JSON's quoting is valid YAML and leaves nothing to YAML's guessing."""
    return json.dumps(value, ensure_ascii=False)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _flatten_cocoa(directory: Path) -> None:
    from exports.cocoa import FILE_NAME

    levels = json.loads((directory / FILE_NAME).read_text(encoding="utf-8"))["annotations"]
    with open(directory / COCOA_FLAT, "w", encoding="utf-8", newline="\n") as out:
        for level in sorted(levels, key=int):
            for ann in levels[level]:
                out.write(json.dumps({"level": int(level), **ann}, sort_keys=True, ensure_ascii=False) + "\n")


def tables_of(format: str) -> tuple[Table, ...]:
    return (*TABLES[format], VOTES_TABLE)


def write_card(directory: str | Path, info: dict, *, title: str, dataset_license: str = "other") -> list[str]:
    """Write the card's files (and a flat table where a format needs one) from `info`, the export's
    provenance as the manifest will hold it (`format`, `source`, `counts`, `stages`, `workers`,
    `answers`, `gold`, `licenses`, `warnings`, `software`); returns the names written."""
    directory = Path(directory)
    fmt = info["format"]
    if fmt == "cocoa":
        _flatten_cocoa(directory)
    tables = [t for t in tables_of(fmt) if (directory / t.file).is_file()]
    (directory / README).write_text(_readme(info, tables, title, dataset_license), encoding="utf-8")
    (directory / CITATION).write_text(_citation(info, title), encoding="utf-8")
    (directory / CROISSANT).write_text(json.dumps(_croissant(directory, info, title, dataset_license), indent=1,
                                                  ensure_ascii=False, sort_keys=True) + "\n", encoding="utf-8")
    return [*CARD_FILES, *([COCOA_FLAT] if fmt == "cocoa" else [])]


def _readme(info: dict, tables: list[Table], title: str, dataset_license: str) -> str:
    lines = ["---", f"pretty_name: {_q(title)}", f"license: {_q(dataset_license)}", "tags:",
             "  - crowdsourcing", f"  - {_q(info['format'])}", "configs:"]
    for i, table in enumerate(tables):
        lines += [f"  - config_name: {_q(table.name)}", f"    data_files: {_q(table.file)}"]
        if table.field is not None:
            lines.append(f"    field: {_q(table.field)}")
        if i == 0:
            lines.append("    default: true")
    lines += ["---", "", f"# {title}", ""]
    original = ORIGINAL_DATASETS.get(info["format"])
    lines += [f"A crowdsourced dataset in the format of the `{info['format']}` release, made with crowdset "
              f"{info['software']['crowdset']['version']}.", ""]
    if original:
        lines += [f"It reproduces the collection of *{original['title']}* ({original['year']}); cite that paper "
                  "with this data (`CITATION.cff`).", ""]
    lines += ["## Tables", "", "| config | file |", "|---|---|"]
    for table in tables:
        lines.append(f"| `{table.name}` | `{table.file}`{f' (key `{table.field}`)' if table.field else ''} |")
    lines += ["", "```python", "import datasets",
              f"ds = datasets.load_dataset(\"<this folder>\", name={_q(tables[0].name)})", "```", ""]
    lines += ["## Datasheet", "", "### Collection process", ""]
    for stage in info.get("stages", []):
        adaptive = stage.get("adaptive")
        votes = f"adaptive redundancy ({adaptive})" if adaptive else f"{_count(stage['redundancy'], 'worker')} per task"
        run = stage.get("consolidation") or {}
        merged = f", merged with `{run['method']}` {json.dumps(run.get('params', {}), sort_keys=True)}" if run else ""
        lines.append(f"- Stage `{stage.get('stage') or stage['name']}` (task kind `{stage['kind']}`): {votes}; "
                     f"workers identified by `{stage.get('identity')}`{merged}.")
    workers, answers = info.get("workers", {}), info.get("answers", {})
    lines += ["", "### Workers", "",
              f"- {_count(workers.get('count', 0), 'worker')} gave {_count(answers.get('count', 0), 'answer')} between "
              f"{answers.get('first_submitted_at')} and {answers.get('last_submitted_at')}.",
              f"- By platform: {json.dumps(workers.get('by_platform', {}), sort_keys=True)}; blocked: "
              f"{workers.get('blocked', 0)}. Worker ids are {workers.get('ids', 'pseudonym')}s.",
              f"- Review: {json.dumps(answers.get('by_review_status', {}), sort_keys=True)}; answers flagged as "
              f"too fast: {answers.get('flagged_too_fast', 0)}; gold tasks: {info.get('gold', {}).get('tasks', 0)}.",
              "- Pay: " + ("; ".join(f"{s['name']}: {s['pay']}" for s in info.get("stages", []) if s.get("pay"))
                           or "not recorded by the service."), ""]
    lines += ["### Instructions shown to workers", ""]
    for stage in info.get("stages", []):
        text = (stage.get("instructions") or "").strip() or "(the task kind's default instructions)"
        lines += [f"**{stage.get('stage') or stage['name']}**", "", *("> " + t for t in text.splitlines()), ""]
    lines += ["### Known biases and limits", "",
              "- Labels are a crowd's consensus, not ground truth: each record keeps its agreement or "
              "probability, and `votes.*` keeps every raw answer so the merge can be re-run.",
              "- Workers self-select on their platform; per-worker skill was estimated, not controlled.",
              *(f"- {w}" for w in info.get("warnings", [])), "", "## Licences", ""]
    licenses = info.get("licenses") or []
    if licenses:
        lines += ["The images keep their source's licences (each image names its licence id):", ""]
        lines += [f"- {lic.get('id')}: {lic.get('name')} {lic.get('url', '')}".rstrip() for lic in licenses]
    else:
        lines.append("The source named no licence for its images: check their terms before publishing.")
    lines += ["", f"The annotations are published under `{dataset_license}`.", ""]
    return "\n".join(lines)


def _citation(info: dict, title: str) -> str:
    lines = ["cff-version: 1.2.0", "message: \"If you use this dataset, please cite the original dataset's paper.\"",
             f"title: {_q(title)}", "type: dataset", "authors:", "  - name: \"crowdset\""]
    original = ORIGINAL_DATASETS.get(info["format"])
    if original:
        lines += ["preferred-citation:", "  type: conference-paper", f"  title: {_q(original['title'])}",
                  f"  year: {original['year']}", f"  collection-title: {_q(original['collection-title'])}",
                  "  authors:"]
        for given, family in original["authors"]:
            lines += [f"    - given-names: {_q(given)}", f"      family-names: {_q(family)}"]
    return "\n".join(lines) + "\n"


def _croissant(directory: Path, info: dict, title: str, dataset_license: str) -> dict:
    files = sorted(p.relative_to(directory).as_posix() for p in directory.rglob("*")
                   if p.is_file() and p.name not in (*CARD_FILES, "manifest.json"))
    distribution = [{"@type": "cr:FileObject", "@id": name, "name": name, "contentUrl": name,
                     "encodingFormat": _ENCODING.get(Path(name).suffix, "application/octet-stream"),
                     "sha256": sha256_file(directory / name)} for name in files]
    original = ORIGINAL_DATASETS.get(info["format"])
    cite = (f"{', '.join(f'{g} {f}' for g, f in original['authors'])}. {original['title']}. "
            f"{original['collection-title']}, {original['year']}.") if original else title
    dataset: dict[str, Any] = {
        "@context": CROISSANT_CONTEXT, "@type": "sc:Dataset", "conformsTo": "http://mlcommons.org/croissant/1.0",
        "name": title, "description": f"A crowdsourced {info['format']} dataset made with crowdset.",
        "citeAs": cite, "license": dataset_license, "url": README,
        "version": info["software"]["crowdset"]["version"], "distribution": distribution,
    }
    if "votes.csv" in files:
        dataset["recordSet"] = [{
            "@type": "cr:RecordSet", "@id": "votes", "name": "votes",
            "description": "Every answer a worker gave, one row each.",
            "field": [{"@type": "cr:Field", "@id": f"votes/{column}", "name": column,
                       "dataType": _CROISSANT_TYPES[kind],
                       "source": {"fileObject": {"@id": "votes.csv"}, "extract": {"column": column}}}
                      for column, kind in VOTE_CSV_TYPES.items()],
        }]
    return dataset
