"""Qualtrics legacy CSV export -> tidy ratings and explanations (identifying columns dropped).

The legacy export has three header rows: column ids, question texts, and
`{"ImportId": ...}`. Ratings are numbers, except the scale's ends, written as
labels such as `1 (No effort at all)` / `7 (A lot of effort)`.
"""

from __future__ import annotations

import codecs
import csv
import json
import re
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow as pa

from pipeline.io.tables import answer_field, table_schema
from pipeline.model.errors import InputError
from pipeline.model.inputs import open_regular_text
from pipeline.model.names import check_name
from pipeline.model.study import AnswerSpec, Study

# Qualtrics' standard columns that identify a person or their device.
IDENTIFYING_COLUMNS: frozenset[str] = frozenset({
    "IPAddress", "LocationLatitude", "LocationLongitude", "RecipientLastName",
    "RecipientFirstName", "RecipientEmail", "ExternalReference", "ExternalDataReference",
    "ResponseId",
})

_LABELLED = re.compile(r"^\s*(-?[0-9]+(?:\.[0-9]+)?)\s*\(.*\)\s*$")  # "7 (A lot of effort)"
_NUMBER = re.compile(r"^\s*-?[0-9]+(?:\.0+)?\s*$")
_PARTICIPANT_NUMBER = re.compile(r"[0-9]+(?:\.0+)?")  # a User ID: 4, or 4.0 as spreadsheets write it


@dataclass(frozen=True)
class Questionnaire:
    """A parsed export: participants in survey row order, and the two tables."""

    participants: tuple[str, ...]
    ratings: pd.DataFrame
    explanations: pd.DataFrame
    source: Path
    answers: pa.Table | None = None  # participants.parquet: one row per participant


def parse_rating(value: str) -> int | None:
    """'4' -> 4, '1 (No effort at all)' -> 1; None if it is neither."""
    labelled = _LABELLED.match(value)
    text = labelled.group(1) if labelled else value
    if not _NUMBER.match(text):
        return None
    return int(text.strip().split(".")[0])  # not via float: 400 digits would overflow it


def _check_unique(path: Path, header: list[str]) -> None:
    """Duplicate export tags (Qualtrics allows them) would make a column ambiguous."""
    first: dict[str, int] = {}
    for i, name in enumerate(header):
        if not name:
            continue  # an unnamed column cannot be referred to
        if name in first:
            raise InputError(path, f"row 1, columns {first[name] + 1} and {i + 1}",
                             f"duplicate column name '{name}'")
        first[name] = i


def _check_delimiter(path: Path, header: list[str] | None) -> None:
    """A header row read as one cell that holds semicolons or tabs: another separator than commas
    (a spreadsheet set to a language that writes decimal commas exports so)."""
    if header is None or len(header) != 1:
        return
    for name, delimiter in (("semicolons", ";"), ("tabs", "\t")):
        if delimiter in header[0]:
            raise InputError(path, "line 1", f"not comma-separated: the header row is separated by "
                             f"{name} (export the responses as CSV with commas)")


def _not_utf8(path: Path) -> InputError:
    """The first byte that is not UTF-8, by line (the text decoder only knows its own buffer)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        return InputError(path, None, f"cannot read questionnaire ({exc.strerror})")
    bom = len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0
    try:
        data[bom:].decode("utf-8")
    except UnicodeDecodeError as exc:
        offset = bom + exc.start
    else:  # cannot happen: the decoder failed on this file
        offset = bom
    line = data.count(b"\n", 0, offset) + 1
    byte = data[offset] if offset < len(data) else 0
    try:
        guess = f", '{bytes([byte]).decode('cp1252')}' in Windows-1252"
        data.decode("cp1252")
    except UnicodeDecodeError:
        guess = ""
    return InputError(path, f"line {line}", f"not UTF-8 text (byte 0x{byte:02x}{guess}): "
                      "export the responses as CSV in UTF-8")


def read_questionnaire(path: str | Path, study: Study, *,
                       participants: Collection[str] | None = None) -> Questionnaire:
    """Read and validate an export; identifying columns are dropped as it is read.

    `participants`: validate and keep only these participants' rows (a session run, so
    that another participant's bad row does not stop it); None: every row (`study
    reproduce`). The header is always checked whole.
    """
    path = Path(path)
    q = study.questionnaire
    start = 1  # the file line where the row being read starts
    try:
        with open_regular_text(path, newline="", encoding="utf-8-sig") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            start = reader.line_num + 1
            _check_delimiter(path, header)
            texts = next(reader, None)
            start = reader.line_num + 1
            import_ids = next(reader, None)
            if header is None or texts is None or import_ids is None:
                raise InputError(path, None, "expected a Qualtrics legacy export with three header rows")
            if not any(cell.lstrip().startswith('{"ImportId"') for cell in import_ids):
                raise InputError(path, "row 3",
                                 'expected the Qualtrics ImportId header row ({"ImportId": ...})')
            _check_unique(path, header)  # the second row (question texts) may repeat
            _check_declared(path, header, study)
            drop = IDENTIFYING_COLUMNS | set(q.identifying_columns)
            keep = [i for i, name in enumerate(header) if name not in drop]
            question = {header[i]: texts[i] if i < len(texts) else "" for i in keep}
            # Identifying values are never held: rows are cut to the kept columns as read.
            rows, start = [], reader.line_num + 1
            for row in reader:
                if any(cell.strip() for cell in row):
                    rows.append((start, [row[i] if i < len(row) else "" for i in keep]))
                start = reader.line_num + 1  # the file line where the next row starts
    except OSError as exc:
        raise InputError(path, None, f"cannot read questionnaire ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise _not_utf8(path) from None
    except csv.Error as exc:
        if str(exc).startswith("field larger than field limit"):
            raise InputError(path, f"line {start}", f"a cell over {csv.field_size_limit()} characters "
                             f"(Python's CSV limit for one answer)") from None
        raise InputError(path, f"line {start}", f"not a readable CSV file: {exc}") from None

    position = {header[i]: k for k, i in enumerate(keep)}  # column -> index in a cut row
    if q.participant_column not in position:
        raise InputError(path, f"column {q.participant_column}",
                         "participant id column (questionnaire.participant_column) is missing")
    rating_columns = []
    for task, action, kind, column in study.rating_columns():
        if column not in position:
            raise InputError(path, f"column {column}",
                             f"{kind} rating of '{action.name}' ({task.key}) is missing")
        rating_columns.append((task.key, action.id, action.name, kind, column))
    for column, _task in q.explanations:
        if column not in position:
            raise InputError(path, f"column {column}", "explanation column is missing")

    for answer in q.answers:
        if answer.column not in position:
            raise InputError(path, f"column {answer.column}", f"answer '{answer.name}' is missing")
    codes_form = _codes_form(path, study, [row for _, row in rows], position)

    lo, hi = q.scale
    found: list[str] = []
    answers: list[dict[str, object]] = []
    ratings: dict[tuple[str, str, int], dict[str, object]] = {}
    explanations = []
    for line, row in rows:
        raw_id = row[position[q.participant_column]].strip()
        if not _PARTICIPANT_NUMBER.fullmatch(raw_id):
            if participants is not None:
                continue  # not one of ours: whose row it is cannot even be told
            raise InputError(path, f"line {line}, column {q.participant_column}",
                             f"expected a participant number (0, 1, 2, ...), got '{raw_id}'")
        participant = check_name(q.participant_id(int(raw_id.split(".")[0])), file=path,
                                 where=f"line {line}, column {q.participant_column}",
                                 what="participant id")
        if participants is not None and participant not in participants:
            continue
        if participant in found:
            raise InputError(path, f"line {line}, participant {participant}, "
                             f"column {q.participant_column}", "duplicated participant")
        found.append(participant)
        for task_key, action_id, action_name, kind, column in rating_columns:
            value = row[position[column]].strip()
            where = f"line {line}, participant {participant}, column {column}"
            if not value:
                raise InputError(path, where, f"missing {kind} rating of '{action_name}'")
            rating = parse_rating(value)
            if rating is None:
                raise InputError(path, where, f"expected a rating {lo}-{hi}, got '{value}'")
            if not lo <= rating <= hi:
                raise InputError(path, where, f"rating {rating} outside {lo}-{hi}")
            record = ratings.setdefault((participant, task_key, action_id), {
                "participant": participant, "task": task_key, "action_id": action_id,
                "action": action_name, "physical": None, "mental": None, "familiarity": None})
            record[kind] = rating
        answers.append({"participant": participant, **{
            spec.name: _answer(path, f"line {line}, participant {participant}, column {spec.column}",
                               spec, row[position[spec.column]].strip(), codes_form=codes_form)
            for spec in q.answers}})
        for column, task_key in q.explanations:
            answer = row[position[column]].strip()
            if answer:
                explanations.append({"participant": participant, "task": task_key,
                                     "question_id": column, "question": question[column],
                                     "answer": answer})

    ratings_table = pd.DataFrame(list(ratings.values()),
                                 columns=["participant", "task", "action_id", "action",
                                          "physical", "mental", "familiarity"])
    for column in ("physical", "mental", "familiarity"):
        ratings_table[column] = ratings_table[column].astype("Int64")
    explanations_table = pd.DataFrame(explanations, columns=[
        "participant", "task", "question_id", "question", "answer"])
    schema = participants_schema(study)
    answers_table = pa.Table.from_pylist(answers, schema=schema) if answers else schema.empty_table()
    return Questionnaire(tuple(found), ratings_table, explanations_table, path, answers_table)


def participants_schema(study: Study) -> pa.Schema:
    """participants.parquet's schema: the declared leading columns, then one field per
    `[[questionnaire.answers]]`, its Qualtrics id, kind and scale or choices in the metadata."""
    base = table_schema("participants")
    fields = list(base)
    for spec in study.questionnaire.answers:
        meta = {"description": spec.description, "qualtrics_id": spec.column}
        if spec.task is not None:
            meta["task"] = spec.task
        if spec.kind == "likert":
            meta["scale"] = f"{spec.scale[0]}-{spec.scale[1]}"
            if spec.labels:
                meta["labels"] = json.dumps({str(k): v for k, v in spec.labels})
        if spec.kind == "choice":
            meta["choices"] = json.dumps(list(spec.choices))
            if spec.codes:
                meta["codes"] = json.dumps(list(spec.codes))
        fields.append(answer_field(spec.name, spec.kind, meta))
    return pa.schema(fields, metadata=base.metadata)


def _check_declared(path: Path, header: list[str], study: Study) -> None:
    """Every export column is declared somewhere in the study file (an undeclared one might
    identify someone); a rename shows as missing and unexpected columns together, in one line.
    Only missing columns are left to the checks below, which say what each one held."""
    q = study.questionnaire
    required = [q.participant_column, *(c for *_, c in study.rating_columns()),
                *(c for c, _ in q.explanations), *(a.column for a in q.answers)]
    declared = {*required, *IDENTIFYING_COLUMNS, *q.identifying_columns, *q.administrative_columns}
    present = {name for name in header if name}
    unexpected = [name for name in header if name and name not in declared]
    missing = list(dict.fromkeys(c for c in required if c not in present))
    if unexpected:
        said = f"missing {', '.join(missing)}; " if missing else ""
        raise InputError(path, "row 1", f"columns do not match the study file's questionnaire "
                         f"mapping: {said}unexpected {', '.join(unexpected)} (declare each export "
                         f"column in study.toml: a rating, an explanation, an answer, identifying "
                         f"or administrative)")


def _codes_form(path: Path, study: Study, rows: list[list[str]], position: dict[str, int]) -> bool:
    """Whether the export writes choices as Qualtrics' numeric codes ("values") instead of
    their text ("labels"): codes when no choice cell is a declared choice and some are numbers
    (another cell, perhaps another participant's, is named as its row is read). Codes are read
    through the study file's `codes`; without them, refused."""
    choices = [a for a in study.questionnaire.answers if a.kind == "choice"]
    cells = [(a, row[position[a.column]].strip()) for a in choices for row in rows]
    if any(cell in a.choices for a, cell in cells) or not any(_NUMBER.match(c) for _, c in cells):
        return False
    for answer in choices:
        if not answer.codes:
            raise InputError(path, f"column {answer.column}", "choices written as numeric codes "
                             "(Qualtrics' \"values\"), but the study file declares no codes for "
                             f"answer '{answer.name}': expected the export with choice text "
                             "(\"labels\"), or codes in study.toml")
    return True


def _answer(path: Path, where: str, spec: AnswerSpec, value: str, *,
            codes_form: bool) -> object:
    """One answer as its declared type; None when the participant left it empty."""
    if not value:
        return None
    if spec.kind == "text":
        return value
    if spec.kind == "likert":
        lo, hi = spec.scale
        number = parse_rating(value)
        if number is None:
            raise InputError(path, where, f"expected an answer {lo}-{hi}, got '{value}'")
        if not lo <= number <= hi:
            raise InputError(path, where, f"answer {number} outside {lo}-{hi}")
        return number
    if codes_form:
        if not _NUMBER.match(value):
            raise InputError(path, where, f"expected a numeric code ({', '.join(map(str, spec.codes))}: "
                             f"the export writes choices as codes), got '{value}'")
        code = int(value.strip().split(".")[0])
        if code not in spec.codes:
            raise InputError(path, where, f"code {code} is none of the declared codes "
                             f"{', '.join(map(str, spec.codes))}")
        return spec.choices[spec.codes.index(code)]
    if value not in spec.choices:
        raise InputError(path, where, f"expected one of {', '.join(repr(c) for c in spec.choices)}, "
                         f"got '{value}'")
    return value
