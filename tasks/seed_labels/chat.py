"""OpenAI-compatible chat exchanges for the VLM summary and the LLM segmenter, logged and replayable.

    endpoint = resolve_endpoint(params.llm)              # base_url + model from params or env, or an error
    log = ExchangeLog.open(params.llm.replay, params.llm.offline)
    client = ChatClient(endpoint, log, options={"temperature": 0})
    text = client.complete(messages, kind="llm", episode=1, attempt=1)
    log.write(out_dir / "llm_exchanges.jsonl")

Every request and its answer is one JSON line (``kind``, ``episode``, ``attempt``, ``model``, ``base_url``,
``prompt_sha256``, the request with images replaced by their hashes, ``answer``, ``answer_sha256``, the
validation outcome, latency, usage). ``prompt_sha256`` hashes the model, the full messages (images
included) and the generation options: a run given the same inputs sends the same hashes, so with
``llm.replay`` naming an earlier log every answer is taken from it instead of the endpoint — a run is
reproducible from its cache and auditable from its lineage.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

from tasks.errors import EspadaError
from tasks.params import LlmParams
from tasks.schemas import atomic_path

EXCHANGES_FILE = "llm_exchanges.jsonl"


class LlmError(EspadaError, RuntimeError):
    """The VLM/LLM gave no valid answer (unreachable endpoint, timeouts, invalid answers after the retries)."""


class LlmConfigError(EspadaError, ValueError):
    """The llm/vlm backend is not configured (no endpoint or model); the message names the params key and env var."""


@dataclass(frozen=True)
class Endpoint:
    base_url: str
    model: str
    api_key_env: str
    timeout_s: float


def resolve_endpoint(
    llm: LlmParams,
    base_url: str | None = None,
    model: str | None = None,
    model_env: str = "ESPADA_LLM_MODEL",
    what: str = "seed_labels.llm",
) -> Endpoint:
    """The endpoint and model name: params first, then ``ESPADA_LLM_BASE_URL`` / ``OPENAI_BASE_URL`` and
    ``model_env``; missing ones are a :class:`LlmConfigError` naming both places."""
    url = (
        base_url or llm.base_url or os.environ.get("ESPADA_LLM_BASE_URL") or os.environ.get("OPENAI_BASE_URL")
    )
    name = (
        model
        or llm.model
        or os.environ.get(model_env)
        or (os.environ.get("ESPADA_LLM_MODEL") if model_env != "ESPADA_LLM_MODEL" else None)
    )
    if not url:
        raise LlmConfigError(
            f"{what}: no endpoint; set seed_labels.llm.base_url in params.yaml or ESPADA_LLM_BASE_URL "
            "(an OpenAI-compatible server, e.g. http://127.0.0.1:8000/v1)"
        )
    if not name:
        raise LlmConfigError(f"{what}: no model name; set {what}.model in params.yaml or {model_env}")
    return Endpoint(url.rstrip("/"), name, llm.api_key_env, llm.timeout_s)


def sha256_json(obj: Any) -> str:
    return hashlib.sha256(
        json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()
    ).hexdigest()


def redact_images(messages: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Messages with every inline image replaced by ``sha256:<hex>`` of its data URL (keeps logs small)."""
    out = []
    for m in messages:
        content = m.get("content")
        if isinstance(content, list):
            parts = []
            for p in content:
                if p.get("type") == "image_url":
                    url = p["image_url"]["url"]
                    parts.append(
                        {
                            "type": "image_url",
                            "image_url": {"url": "sha256:" + hashlib.sha256(url.encode()).hexdigest()},
                        }
                    )
                else:
                    parts.append(p)
            out.append({**m, "content": parts})
        else:
            out.append(dict(m))
    return out


RUN_KEYS = ("time", "latency_s")
"""Record keys that describe one execution, not the exchange: kept in memory, left out of the file."""


class ExchangeLog:
    """Exchanges of one stage run, plus an optional earlier log to replay answers from."""

    def __init__(
        self, cache: dict[str, dict[str, Any]] | None = None, offline: bool = False, source: str | None = None
    ) -> None:
        self.records: list[dict[str, Any]] = []
        self.cache = cache or {}
        self.offline = offline
        self.source = source

    @classmethod
    def open(cls, replay: str | Path | None, offline: bool = False) -> ExchangeLog:
        if replay is None:
            if offline:
                raise LlmConfigError(
                    "seed_labels.llm.offline needs seed_labels.llm.replay (an llm_exchanges.jsonl)"
                )
            return cls()
        path = Path(replay)
        if path.is_dir():
            path = path / EXCHANGES_FILE
        if not path.is_file():
            raise FileNotFoundError(f"{path}: replay cache (seed_labels.llm.replay) not found")
        cache: dict[str, dict[str, Any]] = {}
        for i, line in enumerate(path.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{i}: not a JSON line ({exc})") from exc
            if rec.get("answer") is not None and rec.get("prompt_sha256"):
                cache.setdefault(rec["prompt_sha256"], rec)
        return cls(cache, offline, str(path))

    def lookup(self, prompt_sha256: str) -> dict[str, Any] | None:
        return self.cache.get(prompt_sha256)

    def add(self, record: dict[str, Any]) -> dict[str, Any]:
        self.records.append(record)
        return record

    def write(self, path: Path) -> Path:
        """The exchanges as JSON lines, without wall times and latencies (:data:`RUN_KEYS`): the file is
        a stage output, a function of the requests and answers; :meth:`timings` has those for the run record."""
        with atomic_path(Path(path)) as tmp:
            tmp.write_text(
                "".join(
                    json.dumps(
                        {k: v for k, v in r.items() if k not in RUN_KEYS}, sort_keys=True, ensure_ascii=False
                    )
                    + "\n"
                    for r in self.records
                )
            )
        return Path(path)

    def timings(self) -> dict[str, Any]:
        latencies = [float(r.get("latency_s") or 0.0) for r in self.records]
        return {"requests": len(self.records), "latency_s": round(sum(latencies), 3)}


class ChatClient:
    """Chat completions against one endpoint; every call (or cache hit) is logged."""

    def __init__(self, endpoint: Endpoint, log: ExchangeLog, options: dict[str, Any] | None = None) -> None:
        self.endpoint = endpoint
        self.log = log
        self.options = {k: v for k, v in (options or {}).items() if v is not None}
        self._client: Any = None

    def _openai(self) -> Any:
        if self._client is None:
            from openai import OpenAI

            self._client = OpenAI(
                base_url=self.endpoint.base_url,
                api_key=os.environ.get(self.endpoint.api_key_env) or "EMPTY",
                timeout=self.endpoint.timeout_s,
                max_retries=0,  # retries are ours, and every one is logged
            )
        return self._client

    def prompt_sha256(self, messages: Sequence[dict[str, Any]]) -> str:
        return sha256_json(
            {"model": self.endpoint.model, "messages": list(messages), "options": self.options}
        )

    def complete(
        self, messages: Sequence[dict[str, Any]], kind: str, episode: int, attempt: int
    ) -> tuple[str | None, dict[str, Any]]:
        """The answer text (``None`` on a transport failure) and its log record (validation left to the caller)."""
        digest = self.prompt_sha256(messages)
        record: dict[str, Any] = {
            "kind": kind,
            "episode": episode,
            "attempt": attempt,
            "model": self.endpoint.model,
            "base_url": self.endpoint.base_url,
            "prompt_sha256": digest,
            "request": {"messages": redact_images(messages), "options": self.options},
            "time": time.time(),
        }
        hit = self.log.lookup(digest)
        if hit is not None:
            text = hit["answer"]
            record.update(
                answer=text,
                answer_sha256=hashlib.sha256(text.encode()).hexdigest(),
                cached=True,
                latency_s=0.0,
                usage=hit.get("usage"),
                error=None,
            )
            return text, self.log.add(record)
        if self.log.offline:
            record.update(
                answer=None, cached=False, error=f"not in the replay cache {self.log.source} (offline)"
            )
            return None, self.log.add(record)
        started = time.perf_counter()
        try:
            resp = self._openai().chat.completions.create(
                model=self.endpoint.model, messages=list(messages), **self.options
            )
            text = resp.choices[0].message.content or ""
            usage = resp.usage.model_dump() if getattr(resp, "usage", None) is not None else None
            record.update(
                answer=text, answer_sha256=hashlib.sha256(text.encode()).hexdigest(), usage=usage, error=None
            )
        except Exception as exc:  # openai raises its own hierarchy (timeouts, HTTP status, connection)
            text = None
            record.update(answer=None, error=f"{type(exc).__name__}: {exc}")
        record.update(cached=False, latency_s=time.perf_counter() - started)
        return text, self.log.add(record)


T = TypeVar("T")
Message = dict[str, Any]


@dataclass
class Answer(Generic[T]):
    """What :func:`ask_until_valid` got: the parsed ``value`` (``None``: no attempt gave a valid one)."""

    value: T | None
    attempt: int
    """The attempt that gave ``value`` (the last one made when none did)."""
    record: dict[str, Any]
    """The exchange record of that attempt; ``first`` is the first attempt's."""
    first: dict[str, Any]
    errors: list[str] = field(default_factory=list)
    """One line per failed attempt (``attempt 1: invalid answer: ...``)."""


def ask_until_valid(
    messages: list[Message],
    complete: Callable[[list[Message], int], tuple[str | None, dict[str, Any]]],
    parse: Callable[[str], T],
    invalid: type[Exception],
    max_attempts: int,
    what: str,
    retry: Callable[[str, Exception], list[Message]],
) -> Answer[T]:
    """Ask up to ``max_attempts`` times until ``parse`` accepts the answer text. A failed request is
    retried as it was; an answer ``parse`` rejects (raising ``invalid``) is sent back in the conversation
    with the messages ``retry(text, error)`` gives. Each attempt's exchange record is marked ``valid``
    (and ``validation_error``), the LLM and VLM segmenters' one retry loop."""
    errors: list[str] = []
    first: dict[str, Any] | None = None
    rec: dict[str, Any] = {}
    attempt = 0
    for attempt in range(1, max_attempts + 1):
        text, rec = complete(messages, attempt)
        first = rec if first is None else first
        if text is None:
            rec["valid"] = False
            errors.append(f"attempt {attempt}: {rec['error']}")
            continue
        try:
            value = parse(text)
        except invalid as exc:
            rec["valid"] = False
            rec["validation_error"] = str(exc)
            errors.append(f"attempt {attempt}: invalid {what}: {exc}")
            messages = [*messages, *retry(text, exc)]
            continue
        rec["valid"] = True
        return Answer(value, attempt, rec, first, errors)
    return Answer(None, attempt, rec, first or {}, errors)
