"""Class taxonomies as data: classes, hierarchy, raw-category mapping, groups and per-class facts.

Each taxonomy is a TOML file in ``lt3d/taxonomy/data/`` with its provenance written at the top.
The hierarchy is one ``parent`` mapping (fine class -> superclass -> root); LCA distances and
sibling sets are derived from it. Nothing about a class is decided by code.

A taxonomy maps the raw categories of its own dataset family (``dataset``, e.g. ``nuscenes``).
Another dataset in the same table format uses other raw categories: a *category map* (a TOML
file of ``kind = "category-map"`` in the same folder, e.g. ``lyft``) maps them to the classes of
one or more taxonomies, and ``load_taxonomy(name, categories=...)`` gives the taxonomy with that
raw mapping. The raw-category sets are named by :func:`raw_taxonomies`.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from importlib import resources
from typing import Any

from lt3d.errors import UnknownName

TP_ERRORS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
GROUPS = ("Many", "Medium", "Few")
#: The ``kind`` of a data file: a class taxonomy (the default) or a raw-category map.
KIND_TAXONOMY = "taxonomy"
KIND_CATEGORY_MAP = "category-map"


@dataclass(frozen=True)
class ClassInfo:
    """Per-class facts.

    Attributes:
        name: class name.
        parent: the superclass.
        range_m: evaluation range on the xy ego distance (a box is kept iff ``ego_dist < range_m``).
        yaw_period_rad: period of the orientation error (pi for symmetric classes such as barrier).
        undefined_tp_errors: TP errors that the evaluator sets to NaN for this class.
    """

    name: str
    parent: str
    range_m: float
    yaw_period_rad: float = 2.0 * math.pi
    undefined_tp_errors: tuple[str, ...] = ()


@dataclass(frozen=True)
class Taxonomy:
    """A class taxonomy.

    Attributes:
        name: taxonomy name, e.g. ``nuscenes-lt3d``.
        version: data version of the taxonomy file.
        dataset: the dataset family whose raw categories it maps.
        root: the root of the hierarchy.
        classes: class names in the reference order (model / submission order).
        eval_order: class order of the evaluator's loops and means.
        info: per-class facts.
        superclasses: superclass -> its parent (the root).
        mapping: raw category -> class, for mapped raw categories.
        dropped: raw category -> why it is not mapped.
        raw_categories: every raw category of the dataset.
        groups: class -> frequency group (Many / Medium / Few), where defined.
        group_method: how the groups were obtained (``fixed-lists``, ``train-count-thresholds``,
            ``none``), with ``group_source`` saying where from.
        group_thresholds: (many_min_count, few_max_count) for ``train-count-thresholds``.
        category_map: the category map that ``mapping``, ``dropped``, ``raw_categories`` and
            ``dataset`` come from (``None``: the taxonomy file's own).
    """

    name: str
    version: int
    dataset: str
    root: str
    classes: tuple[str, ...]
    eval_order: tuple[str, ...]
    info: Mapping[str, ClassInfo]
    superclasses: Mapping[str, str]
    mapping: Mapping[str, str]
    dropped: Mapping[str, str]
    raw_categories: tuple[str, ...]
    groups: Mapping[str, str] = field(default_factory=dict)
    group_method: str = "none"
    group_source: str = ""
    group_thresholds: tuple[int, int] | None = None
    category_map: str | None = None

    # -- lookups ---------------------------------------------------------------------------
    def _check(self, cls: str) -> ClassInfo:
        try:
            return self.info[cls]
        except KeyError:
            raise UnknownName(
                f"taxonomy {self.name}: unknown class {cls!r}; expected one of {list(self.classes)}"
            ) from None

    def class_of(self, raw_category: str) -> str | None:
        """Class of a raw category, ``None`` if the taxonomy drops it.

        Raises:
            UnknownName: the raw category is not a category of the dataset.
        """
        if raw_category in self.mapping:
            return self.mapping[raw_category]
        if raw_category in self.dropped:
            return None
        raise UnknownName(f"taxonomy {self.name}: unknown raw category {raw_category!r}")

    def parent(self, node: str) -> str | None:
        """Parent of a class or superclass; ``None`` for the root."""
        if node == self.root:
            return None
        if node in self.superclasses:
            return self.superclasses[node]
        return self._check(node).parent

    def ancestors(self, node: str) -> tuple[str, ...]:
        """The node itself followed by its ancestors up to the root."""
        chain = [node]
        parent = self.parent(node)
        while parent is not None:
            chain.append(parent)
            parent = self.parent(parent)
        return tuple(chain)

    def lca_distance(self, a: str, b: str) -> int:
        """Levels from ``a`` and ``b`` up to their lowest common ancestor.

        0 for the same class, 1 for siblings (same superclass), 2 for classes related only
        through the root. The hierarchy has leaves at equal depth, so this is symmetric.
        """
        self._check(a)
        self._check(b)
        up_a, up_b = self.ancestors(a), self.ancestors(b)
        common = set(up_b)
        for level, node in enumerate(up_a):
            if node in common:
                return max(level, up_b.index(node))
        raise AssertionError("unreachable: every class reaches the root")  # pragma: no cover

    def siblings(self, cls: str) -> tuple[str, ...]:
        """Classes with the same superclass, ``cls`` included, in reference order."""
        parent = self._check(cls).parent
        return tuple(c for c in self.classes if self.info[c].parent == parent)

    def children(self, superclass: str) -> tuple[str, ...]:
        """Classes directly under a superclass, in reference order."""
        if superclass not in self.superclasses:
            raise UnknownName(f"taxonomy {self.name}: unknown superclass {superclass!r}")
        return tuple(c for c in self.classes if self.info[c].parent == superclass)

    def group_of(self, cls: str) -> str | None:
        """Frequency group of a class (Many / Medium / Few); ``None`` where none is defined."""
        self._check(cls)
        return self.groups.get(cls)

    def classes_in_group(self, group: str) -> tuple[str, ...]:
        """Classes of a frequency group, in reference order."""
        if group not in GROUPS:
            raise UnknownName(f"unknown group {group!r}; expected one of {list(GROUPS)}")
        return tuple(c for c in self.classes if self.groups.get(c) == group)

    def with_groups_from_counts(self, train_counts: Mapping[str, int]) -> Taxonomy:
        """Assign groups from train-split instance counts with the taxonomy's thresholds.

        Many iff ``count > many_min_count``, Few iff ``count < few_max_count``, else Medium
        (the paper's >50k / 5k-50k / <5k). A class missing from ``train_counts`` counts 0.

        Raises:
            ValueError: the taxonomy does not define its groups by train counts.
        """
        if self.group_method != "train-count-thresholds" or self.group_thresholds is None:
            raise ValueError(
                f"taxonomy {self.name}: expected group method 'train-count-thresholds', "
                f"got {self.group_method!r}"
            )
        many_min, few_max = self.group_thresholds
        groups: dict[str, str] = {}
        for cls in self.classes:
            n = int(train_counts.get(cls, 0))
            groups[cls] = "Many" if n > many_min else "Few" if n < few_max else "Medium"
        source = f"{self.group_source}; computed from train counts {dict(train_counts)}"
        return replace(self, groups=groups, group_source=source)

    def range_m(self, cls: str) -> float:
        """Evaluation range of a class, in metres."""
        return self._check(cls).range_m


def _strs(value: object, origin: str, key: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"{origin}: {key}: expected a list of strings, got {value!r:.80}")
    return tuple(value)


def _table(value: object, origin: str, key: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"{origin}: {key}: expected a table, got {value!r:.80}")
    return value


def _parse(doc: Mapping[str, Any], origin: str) -> Taxonomy:
    def get(key: str) -> Any:
        if key not in doc:
            raise ValueError(f"{origin}: missing key {key!r}")
        return doc[key]

    classes = _strs(get("classes"), origin, "classes")
    class_docs = _table(get("class"), origin, "class")
    info: dict[str, ClassInfo] = {}
    for cls in classes:
        if cls not in class_docs:
            raise ValueError(f"{origin}: class {cls!r} has no [class.{cls}] table")
        c = _table(class_docs[cls], origin, f"class.{cls}")
        info[cls] = ClassInfo(
            name=cls,
            parent=str(c["parent"]),
            range_m=float(c["range_m"]),
            yaw_period_rad=float(c.get("yaw_period_rad", 2.0 * math.pi)),
            undefined_tp_errors=_strs(
                c.get("undefined_tp_errors", []), origin, f"class.{cls}.undefined_tp_errors"
            ),
        )
    extra = set(class_docs) - set(classes)
    if extra:
        raise ValueError(f"{origin}: [class.*] tables for classes not listed: {sorted(extra)}")
    gdoc = _table(get("groups"), origin, "groups")
    method = str(gdoc["method"])
    groups: dict[str, str] = {}
    thresholds: tuple[int, int] | None = None
    if method == "fixed-lists":
        for g in GROUPS:
            for cls in _strs(gdoc.get(g, []), origin, f"groups.{g}"):
                if cls in groups:
                    raise ValueError(f"{origin}: class {cls!r} is in two groups")
                groups[cls] = g
    elif method == "train-count-thresholds":
        thresholds = (int(gdoc["many_min_count"]), int(gdoc["few_max_count"]))
    elif method != "none":
        raise ValueError(f"{origin}: unknown group method {method!r}")
    return Taxonomy(
        name=str(get("name")),
        version=int(get("version")),
        dataset=str(get("dataset")),
        root=str(get("root")),
        classes=classes,
        eval_order=_strs(get("eval_order"), origin, "eval_order"),
        info=info,
        superclasses={str(k): str(v) for k, v in _table(get("parents"), origin, "parents").items()},
        mapping={str(k): str(v) for k, v in _table(get("mapping"), origin, "mapping").items()},
        dropped={str(k): str(v) for k, v in _table(get("dropped"), origin, "dropped").items()},
        raw_categories=_strs(get("raw_categories"), origin, "raw_categories"),
        groups=groups,
        group_method=method,
        group_source=str(gdoc.get("source", "")),
        group_thresholds=thresholds,
    )


@dataclass(frozen=True)
class CategoryMap:
    """Raw categories of a dataset family mapped to the classes of shipped taxonomies.

    Attributes:
        name: the map's name, e.g. ``lyft``.
        version: data version of the file.
        dataset: the dataset family whose raw categories it maps.
        table_versions: the table-folder versions of that family (e.g. ``v1.01-train``), by
            which ingestion chooses the map when none is named.
        raw_categories: every raw category of the family.
        mappings: taxonomy name -> (raw category -> class), for mapped raw categories.
        dropped: taxonomy name -> (raw category -> why it maps to no class).
    """

    name: str
    version: int
    dataset: str
    table_versions: tuple[str, ...]
    raw_categories: tuple[str, ...]
    mappings: Mapping[str, Mapping[str, str]]
    dropped: Mapping[str, Mapping[str, str]]


def _parse_category_map(doc: Mapping[str, Any], origin: str) -> CategoryMap:
    def get(key: str) -> Any:
        if key not in doc:
            raise ValueError(f"{origin}: missing key {key!r}")
        return doc[key]

    mappings: dict[str, dict[str, str]] = {}
    dropped: dict[str, dict[str, str]] = {}
    for tax_name, tdoc in _table(get("taxonomy"), origin, "taxonomy").items():
        t = _table(tdoc, origin, f"taxonomy.{tax_name}")
        key = f"taxonomy.{tax_name}"
        mapping = _table(t.get("mapping"), origin, f"{key}.mapping")
        drop = _table(t.get("dropped", {}), origin, f"{key}.dropped")
        mappings[str(tax_name)] = {str(k): str(v) for k, v in mapping.items()}
        dropped[str(tax_name)] = {str(k): str(v) for k, v in drop.items()}
    return CategoryMap(
        name=str(get("name")),
        version=int(get("version")),
        dataset=str(get("dataset")),
        table_versions=_strs(get("table_versions"), origin, "table_versions"),
        raw_categories=_strs(get("raw_categories"), origin, "raw_categories"),
        mappings=mappings,
        dropped=dropped,
    )


@cache
def _data_file(name: str) -> dict[str, Any]:
    """The parsed TOML data file ``lt3d/taxonomy/data/<name>.toml`` (read once)."""
    res = resources.files("lt3d.taxonomy").joinpath("data", f"{name}.toml")
    return tomllib.loads(res.read_text())


def _data_names(kind: str) -> tuple[str, ...]:
    files = resources.files("lt3d.taxonomy").joinpath("data").iterdir()
    names = sorted(f.name.removesuffix(".toml") for f in files if f.name.endswith(".toml"))
    return tuple(n for n in names if _data_file(n).get("kind", KIND_TAXONOMY) == kind)


def available_taxonomies() -> tuple[str, ...]:
    """Names of the taxonomies shipped with lt3d (category maps are not taxonomies)."""
    return _data_names(KIND_TAXONOMY)


def available_category_maps() -> tuple[str, ...]:
    """Names of the category maps shipped with lt3d (e.g. ``lyft``)."""
    return _data_names(KIND_CATEGORY_MAP)


def raw_taxonomies() -> tuple[str, ...]:
    """Names of the raw-category sets: each taxonomy's own dataset family and each category map.

    These are the values of ``load_taxonomy(..., categories=NAME)`` (e.g. ``nuscenes``, the
    raw categories of the nuScenes taxonomies themselves, and ``lyft``).
    """
    own = {load_taxonomy(n).dataset for n in available_taxonomies()}
    return tuple(sorted(own | set(available_category_maps())))


@cache
def load_category_map(name: str) -> CategoryMap:
    """Load a shipped category map by name (``lyft``).

    Raises:
        UnknownName: no category map of that name.
    """
    if name not in available_category_maps():
        raise UnknownName(
            f"unknown category map {name!r}; expected one of {list(available_category_maps())}"
        )
    return _parse_category_map(_data_file(name), f"category map file {name}.toml")


def category_map_for_version(version: str) -> str | None:
    """The category map whose dataset family has table folder ``version``, if any.

    ``v1.01-train`` -> ``lyft``; a nuScenes version (``v1.0-mini``) -> ``None`` (the nuScenes
    taxonomies map its raw categories themselves).
    """
    for name in available_category_maps():
        if version in load_category_map(name).table_versions:
            return name
    return None


@cache
def load_taxonomy(name: str, categories: str | None = None) -> Taxonomy:
    """Load a shipped taxonomy by name (``nuscenes-lt3d``, ``nuscenes-detection``, ``av2-lt3d``).

    Args:
        name: the taxonomy.
        categories: whose raw categories it maps (one of :func:`raw_taxonomies`): ``None`` or
            the taxonomy's own ``dataset`` for its own mapping, or a category map (``lyft``),
            whose mapping to this taxonomy's classes replaces it. Classes, hierarchy, groups and
            per-class facts are the taxonomy's in both cases.

    Raises:
        UnknownName: no taxonomy of that name, no such raw-category set, or a category map
            that does not map to this taxonomy.
    """
    if name not in available_taxonomies():
        hint = (
            f" ({name!r} is a category map: name it as categories=)"
            if name in available_category_maps()
            else ""
        )
        raise UnknownName(
            f"unknown taxonomy {name!r}; expected one of {list(available_taxonomies())}{hint}"
        )
    if categories is None:
        return _parse(_data_file(name), f"taxonomy file {name}.toml")
    tax = load_taxonomy(name)
    if categories == tax.dataset:
        return tax
    usable = [tax.dataset] + [
        m for m in available_category_maps() if name in load_category_map(m).mappings
    ]
    if categories not in usable:
        what = (
            f"no category map maps {categories} raw categories to taxonomy {name!r}"
            if categories in raw_taxonomies()
            else f"unknown raw taxonomy {categories!r}"
        )
        raise UnknownName(f"{what}; expected one of {usable}")
    return with_category_map(tax, load_category_map(categories))


def with_category_map(tax: Taxonomy, cmap: CategoryMap) -> Taxonomy:
    """``tax`` with the raw mapping of ``cmap`` (the rest is ``tax``'s own).

    Raises:
        UnknownName: ``cmap`` does not map to ``tax``.
    """
    if tax.name not in cmap.mappings:
        raise UnknownName(
            f"category map {cmap.name!r} maps no raw category to taxonomy {tax.name!r}; "
            f"it maps to {sorted(cmap.mappings)}"
        )
    return replace(
        tax,
        dataset=cmap.dataset,
        mapping=dict(cmap.mappings[tax.name]),
        dropped=dict(cmap.dropped.get(tax.name, {})),
        raw_categories=cmap.raw_categories,
        category_map=cmap.name,
    )


def validate(tax: Taxonomy) -> list[str]:
    """Consistency problems of a taxonomy (empty when consistent).

    Checks: no duplicate classes or raw categories; eval order is a permutation of the classes;
    every class reaches the root through declared superclasses; class and superclass names are
    disjoint; every raw category is mapped or dropped, exactly once; mappings target known
    classes; undefined TP errors are known error names; fixed groups cover every class; every
    class has a raw category (not required under a category map: another dataset family need
    not have every class, e.g. Lyft has no trailer).
    """
    problems: list[str] = []

    def dupes(seq: Sequence[str]) -> set[str]:
        return {x for x in seq if seq.count(x) > 1}

    if dupes(list(tax.classes)):
        problems.append(f"duplicate classes {sorted(dupes(list(tax.classes)))}")
    if dupes(list(tax.raw_categories)):
        problems.append(f"duplicate raw categories {sorted(dupes(list(tax.raw_categories)))}")
    if sorted(tax.eval_order) != sorted(tax.classes):
        problems.append("eval_order is not a permutation of classes")
    overlap = set(tax.classes) & (set(tax.superclasses) | {tax.root})
    if overlap:
        problems.append(f"names used both as class and superclass: {sorted(overlap)}")
    for sup, par in tax.superclasses.items():
        if par != tax.root:
            problems.append(f"superclass {sup!r} has parent {par!r}, expected the root")
    for cls in tax.classes:
        par = tax.info[cls].parent
        if par not in tax.superclasses:
            problems.append(f"class {cls!r} has undeclared parent {par!r}")
        for err in tax.info[cls].undefined_tp_errors:
            if err not in TP_ERRORS:
                problems.append(f"class {cls!r}: unknown TP error {err!r}")
    both = set(tax.mapping) & set(tax.dropped)
    if both:
        problems.append(f"raw categories both mapped and dropped: {sorted(both)}")
    covered = set(tax.mapping) | set(tax.dropped)
    if covered != set(tax.raw_categories):
        problems.append(
            "mapping does not cover raw categories: "
            f"missing {sorted(set(tax.raw_categories) - covered)}"
            f", unknown {sorted(covered - set(tax.raw_categories))}"
        )
    bad = {r: c for r, c in tax.mapping.items() if c not in tax.info}
    if bad:
        problems.append(f"mapping to unknown classes: {bad}")
    unmapped = set(tax.classes) - set(tax.mapping.values())
    if unmapped and tax.category_map is None:
        problems.append(f"classes no raw category maps to: {sorted(unmapped)}")
    if tax.group_method == "fixed-lists" and set(tax.groups) != set(tax.classes):
        problems.append(f"classes without a group: {sorted(set(tax.classes) - set(tax.groups))}")
    return problems


def validate_category_map(cmap: CategoryMap) -> list[str]:
    """Consistency problems of a category map (empty when consistent).

    Checks: every taxonomy it maps to exists, and the taxonomy with this map's raw mapping
    passes :func:`validate` (every raw category mapped or dropped exactly once, known classes).
    """
    problems: list[str] = []
    if not cmap.mappings:
        problems.append("maps to no taxonomy")
    for tax_name in sorted(cmap.mappings):
        if tax_name not in available_taxonomies():
            problems.append(f"maps to unknown taxonomy {tax_name!r}")
            continue
        tax = with_category_map(load_taxonomy(tax_name), cmap)
        problems += [f"{tax_name}: {p}" for p in validate(tax)]
    return problems


def class_translation(src: str, dst: str) -> dict[str, str | None]:
    """Map the classes of taxonomy ``src`` to ``dst`` through their raw categories.

    A class maps to the ``dst`` class shared by all of its raw categories, or to ``None`` when
    they have none or several (e.g. nuscenes-lt3d ``adult`` -> nuscenes-detection ``pedestrian``,
    ``emergency_vehicle`` -> ``None``).
    """
    a, b = load_taxonomy(src), load_taxonomy(dst)
    out: dict[str, str | None] = {}
    for cls in a.classes:
        targets = {b.mapping.get(raw) for raw, c in a.mapping.items() if c == cls}
        out[cls] = targets.pop() if len(targets) == 1 else None
    return out
