"""The operator's job pages: start a refinement (base version, method and its settings, strokes), the job list,
and one job (status, log, log-likelihood curve), which refreshes itself while the job runs."""

from __future__ import annotations

import re
from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, Form, Request
from fastapi.responses import Response
from pydantic import ValidationError
from sqlalchemy.orm import Session

from courtside.schemas import JobStatus, RefineRequest, RowId
from server.api.jobs import get_job, list_jobs
from server.audit import Actor
from server.db import Database
from server.errors import ProblemError
from server.models import PrimitiveVersion
from server.pagination import decode_cursor
from server.refine import DEFAULT_METHOD, method_of, request_refinement
from server.web.operator import log_likelihood_chart, performance_table, robot_versions, robots_and_choice
from server.web.render import PageRoute, redirect, render
from server.web.session import OperatorForm, OperatorPage, WebSession

router = APIRouter(route_class=PageRoute, include_in_schema=False)
JOB_PAGE_SIZE = 50
DEFAULTS = {
    "method": DEFAULT_METHOD,
    "weighting": "rank",
    "kl_bound": "1",
    "mean_rate": "1",
    "adapt_step": "on",
    "reuse": "3",
    "beta": "1",
    "prior": "hold",
    "source": "auto",
    "n_eff": "n",
    "n_eff_value": "",
    "max_iter": "20",
    "n_sigma": "2",
    "strokes": "all",
    "ids": "",
}


def _form_context(request: Request, web: WebSession, robot: int | None, base: int | None) -> dict[str, Any]:
    database: Database = request.app.state.database
    with database.reading() as session:
        robots, chosen = robots_and_choice(session, web.principal, robot)
        context: dict[str, Any] = {"robots": robots, "robot": chosen, "base": base, "versions": [], "scored": {}}
        if chosen is not None:
            context["versions"] = robot_versions(session, web.principal, chosen.id)
            table = performance_table(request, session, web.principal, chosen.id)
            context["scored"] = {row.version_id: row.n for row in table.rows}
    return context


@router.get("/operator/refine")
def refine_form(request: Request, web: OperatorPage, robot: int | None = None, version: int | None = None) -> Response:
    context = _form_context(request, web, robot, version)
    return render(
        request,
        "operator/refine.html",
        {**context, "values": DEFAULTS, "errors": {}, "default_method": DEFAULT_METHOD},
        web=web,
    )


def _stroke_ids(text: str) -> list[int]:
    parts = [part for part in re.split(r"[\s,;]+", text.strip()) if part]
    try:
        return [int(part) for part in parts]
    except ValueError as exc:
        raise ValueError("stroke ids must be whole numbers separated by commas or spaces") from exc


def _field_errors(exc: ValidationError) -> dict[str, str]:
    errors: dict[str, str] = {}
    for error in exc.errors():
        name = str(error["loc"][0]) if error["loc"] else "form"
        errors.setdefault(name, str(error["msg"]).removeprefix("Value error, "))
    return errors


@router.post("/operator/refine")
def refine(
    request: Request,
    web: OperatorForm,
    base_version_id: Annotated[RowId, Form()],
    strokes: Annotated[str, Form(pattern="^(all|listed)$")] = "all",
    ids: Annotated[str, Form(max_length=20_000)] = "",
    method: Annotated[str, Form(pattern="^(weighted-em|search)$")] = DEFAULT_METHOD,
    weighting: Annotated[str, Form(pattern="^(rank|reps|softmax)$")] = "rank",
    kl_bound: Annotated[str, Form(max_length=32)] = "1",
    mean_rate: Annotated[str, Form(max_length=32)] = "1",
    adapt_step: Annotated[str, Form(pattern="^(on)?$")] = "",
    reuse: Annotated[str, Form(max_length=8)] = "3",
    beta: Annotated[str, Form(max_length=32)] = "1",
    n_eff: Annotated[str, Form(pattern="^(n|kish|value)$")] = "n",
    prior: Annotated[str, Form(pattern="^(none|empirical|hold)$")] = "hold",
    source: Annotated[str, Form(pattern="^(auto|exploration|measured)$")] = "auto",
    n_eff_value: Annotated[str, Form(max_length=32)] = "",
    max_iter: Annotated[str, Form(max_length=8)] = "20",
    n_sigma: Annotated[str, Form(max_length=32)] = "2",
) -> Response:
    values = {
        "method": method,
        "weighting": weighting,
        "kl_bound": kl_bound,
        "mean_rate": mean_rate,
        "adapt_step": adapt_step,
        "reuse": reuse,
        "beta": beta,
        "n_eff": n_eff,
        "prior": prior,
        "source": source,
        "n_eff_value": n_eff_value,
        "max_iter": max_iter,
        "n_sigma": n_sigma,
        "strokes": strokes,
        "ids": ids,
    }
    errors: dict[str, str] = {}
    body: RefineRequest | None = None
    try:
        chosen: list[int] | str = _stroke_ids(ids) if strokes == "listed" else "all scored"
    except ValueError as exc:
        errors["stroke_ids"] = str(exc)
        chosen = "all scored"
    if not errors:
        try:
            body = RefineRequest(
                base_version_id=base_version_id,
                stroke_ids=chosen,
                method=method,
                weighting=weighting,
                kl_bound=kl_bound,
                mean_rate=mean_rate,
                adapt_step=adapt_step == "on",
                reuse=reuse,
                beta=beta,
                n_eff=n_eff_value if n_eff == "value" else n_eff,
                prior=prior,
                source=source,
                max_iter=max_iter,
                n_sigma=n_sigma,
            )
        except ValidationError as exc:
            errors = _field_errors(exc)
    database: Database = request.app.state.database
    if body is not None:
        try:
            with database.transaction() as session:
                job = request_refinement(
                    session, body, actor=Actor.of(web.principal), settings=request.app.state.settings
                )
                job_id = job.id
        except ProblemError as exc:
            errors["form"] = exc.detail
        else:
            return redirect(f"/operator/jobs/{job_id}", f"Refinement job {job_id} is queued.")
    with database.reading() as session:
        robot_id = _robot_of(session, base_version_id)
    context = _form_context(request, web, robot_id, base_version_id)
    return render(
        request,
        "operator/refine.html",
        {**context, "values": values, "errors": errors, "default_method": DEFAULT_METHOD},
        status=422,
        web=web,
    )


def _robot_of(session: Session, version_id: int) -> int | None:
    return session.scalar(sa.select(PrimitiveVersion.robot_id).where(PrimitiveVersion.id == version_id))


@router.get("/operator/jobs")
def jobs_page(
    request: Request,
    web: OperatorPage,
    kind: str | None = None,
    status: JobStatus | None = None,
    cursor: str | None = None,
) -> Response:
    decode_cursor(cursor)
    database: Database = request.app.state.database
    with database.reading() as session:
        page = list_jobs(web.principal, session, kind=kind, status=status, cursor=cursor, limit=JOB_PAGE_SIZE)
    return render(request, "operator/jobs.html", {"page": page, "kind": kind, "status": status}, web=web)


@router.get("/operator/jobs/{job_id}")
def job_page(request: Request, job_id: RowId, web: OperatorPage, fragment: bool = False) -> Response:
    database: Database = request.app.state.database
    with database.reading() as session:
        job = get_job(job_id, web.principal, session)
    result = job.result or {}
    context = {
        "job": job,
        "method": method_of(job.payload),
        "result": result,
        "em_chart": log_likelihood_chart(result.get("log_likelihoods"), chart_id=f"job-{job.id}-em"),
        "finished": job.status in ("succeeded", "failed"),
    }
    return render(request, "operator/job_status.html" if fragment else "operator/job.html", context, web=web)
