"""The policies and models a running service answers with, loaded once in the lifespan.

``PolicyRegistry.load(settings)`` builds the analytic policy and loads every learned
model found under ``Settings.model_dir`` through a *model loader*, a plain callable
``loader(directory) -> LoadedModel``. The default loader, ``load_learned_model``,
verifies the bundle (sha256 and graph I/O against its manifest, then a warm-up run)
and wraps it in ``service.policies.learned.LearnedPolicy``; tests and other model
formats pass their own. Routes only ever ask the registry three things: can the
default answer (``readiness``), which predictor answers this request (``select``), and
what is loaded (``cards``, ``identities``), so a new kind of model needs no route change.

A model that is missing or fails verification does not stop the process: it is left
out, its reason is kept, readiness is refused with that reason while the default
policy is the learned one, and requests for ``policy: analytic`` are still answered.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal, Protocol

from service import schemas
from service.errors import InvalidFieldError, ServiceUnavailableError
from service.settings import Settings
from service.types import ModelIdentity, Prediction, PredictParams, Scoring

logger = logging.getLogger(__name__)

PolicyName = Literal["learned", "analytic"]
POLICY_LEARNED: Final = "learned"
POLICY_ANALYTIC: Final = "analytic"
#: A directory holding this file is one model (the export's manifest).
MANIFEST_FILE = "manifest.json"
CODE_MODEL_UNAVAILABLE = "model_unavailable"
CODE_NOT_READY = "not_ready"


class PredictorLike(Protocol):
    """What routes need of ``service.predictor.Predictor``."""

    def predict(
        self, depth_m: Any, intrinsics: Any, T_base_cam: Any, params: PredictParams
    ) -> Prediction: ...

    def score(
        self, depth_m: Any, intrinsics: Any, T_base_cam: Any, params: PredictParams,
        queries: Any, point_scorer: Any = None,
    ) -> Scoring: ...


#: Builds a predictor from ``{policy name: policy}`` and the default policy name.
PredictorFactory = Callable[[Mapping[str, Any], str], PredictorLike]


@dataclass(frozen=True)
class LoadedModel:
    """A learned model ready to answer: the policy object and its ``/v1/models`` card."""

    policy: Any
    card: schemas.ModelCard
    #: The bundle's single-point scorer (``service.inference.single_point``), if it has one.
    point_scorer: Any = None

    @property
    def name(self) -> str:
        return self.card.name

    @property
    def identity(self) -> ModelIdentity:
        return ModelIdentity(self.card.name, self.card.version, self.card.sha256)


ModelLoader = Callable[[Path], LoadedModel]


def load_learned_model(directory: Path) -> LoadedModel:
    """Default model loader: a verified, warmed-up ONNX bundle behind ``LearnedPolicy``.

    Raises whatever the bundle loader raises (``service.inference.manifest.BundleError``
    with the reason) when the model is missing, altered or does not match its manifest.
    """
    from service.inference.manifest import load_bundle
    from service.policies.learned import LearnedPolicy

    bundle = load_bundle(directory)
    manifest = bundle.manifest
    card = schemas.ModelCard(
        name=manifest.name,
        version=manifest.version,
        sha256=manifest.sha256,
        policy=POLICY_LEARNED,
        num_points=manifest.num_points,
        metrics=dict(manifest.metrics),
        inputs=[spec.model_dump(mode="json") for spec in manifest.inputs],
        outputs=[spec.model_dump(mode="json") for spec in manifest.outputs],
    )
    return LoadedModel(policy=LearnedPolicy(bundle), card=card,
                       point_scorer=load_point_scorer(directory))


def load_point_scorer(directory: Path) -> Any:
    """The single-point scorer shipped in ``directory/single_point``, or None when the
    bundle has none or it fails verification (logged: ``/v1/score`` then answers
    ``score: null``, everything else is unaffected)."""
    from service.inference.manifest import BundleError
    from service.inference.single_point import SINGLE_POINT_DIR, load_single_point

    path = directory / SINGLE_POINT_DIR
    if not path.is_dir():
        return None
    try:
        scorer = load_single_point(path)
    except BundleError as exc:
        logger.error("single-point scorer in %s not loaded: %s", path, exc)
        return None
    logger.info("single-point scorer %s version %s sha256 %s loaded from %s",
                scorer.manifest.name, scorer.manifest.version, scorer.manifest.sha256, path)
    return scorer


def default_predictor_factory(policies: Mapping[str, Any], default_policy: str) -> PredictorLike:
    """``service.predictor.Predictor`` over ``policies``, warmed up (``Predictor.warm_up``)
    so that the first request is answered as fast as the next."""
    from service.predictor import Predictor

    predictor = Predictor(dict(policies), default_policy)
    try:
        logger.info("predictor warmed up in %.0f ms", predictor.warm_up())
    except Exception:
        # A policy that cannot answer the warm-up frame fails each request the same
        # way, with the error the route maps; starting the service is not the place.
        logger.exception("predictor warm-up failed; requests will report the error")
    return predictor


def default_analytic_policy() -> Any:
    """The analytic (geometric seal/wrench) policy with its default parameters."""
    from service.policies.analytic import AnalyticPolicy

    return AnalyticPolicy()


def discover_model_dirs(model_dir: Path, names: Sequence[str]) -> tuple[list[Path], list[str]]:
    """Model directories under ``model_dir``, and a problem per one that cannot be found.

    ``model_dir`` is itself a model when it holds a manifest; otherwise each
    sub-directory holding one is. ``names`` (when not empty) selects sub-directories.
    """
    if not model_dir.is_dir():
        return [], [f"model directory {model_dir} does not exist"]
    if (model_dir / MANIFEST_FILE).is_file() and not names:
        return [model_dir], []
    found = {p.name: p for p in sorted(model_dir.iterdir())
             if p.is_dir() and (p / MANIFEST_FILE).is_file()}
    if not names:
        if not found:
            return [], [f"no model (a directory with {MANIFEST_FILE}) in {model_dir}"]
        return list(found.values()), []
    problems = [f"model {name!r} not found in {model_dir}" for name in names if name not in found]
    return [found[name] for name in names if name in found], problems


@dataclass
class PolicyRegistry:
    """Loaded policies and models, and the predictors that answer with them."""

    default_policy: PolicyName
    analytic: Any | None
    analytic_identity: ModelIdentity | None
    models: dict[str, LoadedModel]
    default_model: str | None
    problems: list[str] = field(default_factory=list)
    retry_after_s: float = 1.0
    predictor_factory: PredictorFactory = default_predictor_factory
    _predictors: dict[str | None, PredictorLike] = field(default_factory=dict, repr=False)

    @classmethod
    def load(
        cls,
        settings: Settings,
        *,
        model_loader: ModelLoader = load_learned_model,
        analytic_factory: Callable[[], Any] = default_analytic_policy,
        predictor_factory: PredictorFactory = default_predictor_factory,
    ) -> PolicyRegistry:
        """Build every policy ``settings`` asks for; failures are recorded, not raised."""
        problems: list[str] = []
        analytic = None
        analytic_identity = None
        try:
            analytic = analytic_factory()
            analytic_identity = _identity_of(analytic, POLICY_ANALYTIC)
        except Exception as exc:  # a broken policy must not keep the process from starting
            logger.exception("analytic policy could not be built")
            problems.append(f"analytic policy could not be built: {exc}")

        models: dict[str, LoadedModel] = {}
        if settings.model_dir is not None:
            directories, missing = discover_model_dirs(settings.model_dir, settings.models)
            problems.extend(missing)
            for directory in directories:
                try:
                    loaded = model_loader(directory)
                except Exception as exc:  # any failure of one model is a reason, not a crash
                    logger.error("model in %s not loaded: %s", directory, exc)
                    problems.append(f"model in {directory} not loaded: {exc}")
                    continue
                models[loaded.name] = loaded
                logger.info("model %s version %s sha256 %s loaded from %s",
                            loaded.name, loaded.card.version, loaded.card.sha256, directory)

        default_policy: PolicyName = settings.default_policy or (
            POLICY_LEARNED if settings.model_dir is not None else POLICY_ANALYTIC
        )
        default_model = settings.default_model
        if default_model is None and models:
            default_model = sorted(models)[0]
        if default_model is not None and default_model not in models:
            problems.append(f"default model {default_model!r} is not loaded")
        registry = cls(
            default_policy=default_policy,
            analytic=analytic,
            analytic_identity=analytic_identity,
            models=models,
            default_model=default_model,
            problems=problems,
            retry_after_s=settings.retry_after_s,
            predictor_factory=predictor_factory,
        )
        registry._build_predictors()
        return registry

    def _build_predictors(self) -> None:
        base = {POLICY_ANALYTIC: self.analytic} if self.analytic is not None else {}
        if base:
            self._predictors[None] = self.predictor_factory(base, POLICY_ANALYTIC)
        for name, model in self.models.items():
            self._predictors[name] = self.predictor_factory(
                {**base, POLICY_LEARNED: model.policy}, POLICY_LEARNED
            )

    # ----------------------------------------------------------------- queries

    def readiness(self) -> tuple[bool, str]:
        """``(ready, why)``: whether a request naming no policy can be answered now."""
        if self.default_policy == POLICY_ANALYTIC:
            if self.analytic is None:
                return False, "; ".join(self.problems) or "analytic policy is not available"
            return True, "analytic policy ready"
        if self.default_model is None or self.default_model not in self.models:
            reason = "; ".join(self.problems) or "no learned model is loaded"
            return False, f"default policy 'learned' cannot answer: {reason}"
        return True, f"learned model {self.default_model} ready"

    def select(self, policy: str | None, model: str | None) -> tuple[str, PredictorLike]:
        """The policy name and predictor that answer a request asking for ``policy``
        (``None``: the default) and ``model`` (``None``: the default model).

        Raises 422 naming ``model`` for an unknown model name, 503 ``model_unavailable``
        when the policy asked for (or defaulted to) is not loaded.
        """
        chosen = policy or self.default_policy
        if chosen == POLICY_ANALYTIC:
            if model is not None:
                raise InvalidFieldError("only applies to policy 'learned'", field="model")
            predictor = self._predictors.get(None)
            if predictor is None:
                raise ServiceUnavailableError("the analytic policy is not available",
                                              code=CODE_MODEL_UNAVAILABLE,
                                              retry_after_s=self.retry_after_s)
            return chosen, predictor
        name = model or self.default_model
        if model is not None and model not in self.models:
            known = ", ".join(sorted(self.models)) or "none"
            raise InvalidFieldError(f"no loaded model is named {model!r} (loaded: {known})",
                                    field="model")
        if name is None or name not in self.models:
            reason = "; ".join(self.problems) or "no learned model is configured"
            raise ServiceUnavailableError(
                f"policy 'learned' is not available ({reason}); "
                "'policy': 'analytic' can still be answered",
                code=CODE_MODEL_UNAVAILABLE,
                retry_after_s=self.retry_after_s,
            )
        return chosen, self._predictors[name]

    def select_scorer(self, model: str | None) -> tuple[PredictorLike, Any]:
        """The predictor and single-point scorer (None: no scorer) answering a score
        request naming ``model`` (None: the default model). The analytic breakdown needs
        no network: without a usable learned model the analytic predictor answers."""
        if model is not None and model not in self.models:
            known = ", ".join(sorted(self.models)) or "none"
            raise InvalidFieldError(f"no loaded model is named {model!r} (loaded: {known})",
                                    field="model")
        name = model or self.default_model
        loaded = self.models.get(name) if name is not None else None
        if loaded is not None and (model is not None or self.default_policy == POLICY_LEARNED):
            return self._predictors[loaded.name], loaded.point_scorer
        predictor = self._predictors.get(None)
        if predictor is None:
            raise ServiceUnavailableError("no policy is available to score with",
                                          code=CODE_MODEL_UNAVAILABLE,
                                          retry_after_s=self.retry_after_s)
        return predictor, None if loaded is None else loaded.point_scorer

    def cards(self) -> list[schemas.ModelCard]:
        """What ``/v1/models`` lists: the analytic policy, then every learned model."""
        cards = []
        if self.analytic_identity is not None:
            identity = self.analytic_identity
            cards.append(schemas.ModelCard(
                name=identity.name, version=identity.version, sha256=identity.sha256,
                policy=POLICY_ANALYTIC, default=self.default_policy == POLICY_ANALYTIC,
            ))
        for name in sorted(self.models):
            card = self.models[name].card
            is_default = self.default_policy == POLICY_LEARNED and name == self.default_model
            cards.append(card.model_copy(update={"default": is_default}))
        return cards

    def identities(self) -> list[tuple[str, ModelIdentity]]:
        """``(policy, identity)`` of everything loaded, for the model-info metric."""
        pairs = []
        if self.analytic_identity is not None:
            pairs.append((POLICY_ANALYTIC, self.analytic_identity))
        pairs.extend((POLICY_LEARNED, model.identity) for model in self.models.values())
        return pairs


def _identity_of(policy: Any, fallback_name: str) -> ModelIdentity:
    identity = getattr(policy, "identity", None)
    if isinstance(identity, ModelIdentity):
        return identity
    raise TypeError(f"policy {fallback_name!r} exposes no ModelIdentity as .identity")
