"""The results database: one row per camera, SQLAlchemy 2 (SQLite by default, PostgreSQL by URL).

``camera_id`` is the primary key, so a camera can never be recorded twice; a rerun with changed
inputs replaces the row. Each row is written in one transaction (:meth:`Database.record`), only
after the model file it names is durable on disk. Only the process that runs the batch writes;
workers never touch the database (they need no database access, only the shared file system).
"""
from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

from sqlalchemy import JSON, DateTime, Float, Integer, String, Text, create_engine, inspect, select
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column

from ..errors import InputError


class Base(DeclarativeBase):
    pass


class CameraResult(Base):
    __tablename__ = "raycal_camera_results"

    camera_id: Mapped[str] = mapped_column(String(200), primary_key=True)
    serial: Mapped[str | None] = mapped_column(String(200))
    input_sha256: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16))              # "ok" | "failed"
    error_kind: Mapped[str | None] = mapped_column(String(16))   # input | degenerate | not-built | internal
    error: Mapped[str | None] = mapped_column(Text)              # one line
    model: Mapped[str | None] = mapped_column(String(64))
    model_path: Mapped[str | None] = mapped_column(Text)
    model_sha256: Mapped[str | None] = mapped_column(String(64))
    rms_px: Mapped[float | None] = mapped_column(Float)
    heldout_rms_px: Mapped[float | None] = mapped_column(Float)
    heldout: Mapped[str | None] = mapped_column(String(32))      # protocol, e.g. "even-odd"
    views: Mapped[int | None] = mapped_column(Integer)
    points: Mapped[int | None] = mapped_column(Integer)
    parameters: Mapped[dict | None] = mapped_column(JSON)        # name -> value
    sigmas: Mapped[dict | None] = mapped_column(JSON)            # name -> σ (key parameters)
    timings: Mapped[dict | None] = mapped_column(JSON)           # stage -> seconds
    worker: Mapped[str | None] = mapped_column(String(200))
    raycal_version: Mapped[str] = mapped_column(String(32))
    finished_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))

    def to_json(self) -> dict:
        return {"id": self.camera_id, "status": self.status, "rms_px": self.rms_px,
                "model_path": self.model_path, "model_sha256": self.model_sha256}


COLUMNS = tuple(c.name for c in CameraResult.__table__.columns)


def engine_url(url: str) -> str:
    """A SQLAlchemy URL; a plain file path means SQLite (``results.db`` → ``sqlite:///…``), and
    ``postgresql://`` uses whichever of psycopg 3 / psycopg2 is installed."""
    url = str(url)
    if url.startswith(("postgresql://", "postgres://")):
        # no driver named: the installed one (SQLAlchemy 2.1 would assume psycopg 3)
        import importlib.util
        drv = "psycopg" if importlib.util.find_spec("psycopg") else "psycopg2"
        return f"postgresql+{drv}://" + url.split("://", 1)[1]
    if "://" in url:
        return url
    return "sqlite:///" + str(Path(url).resolve())


class Database:
    """A results database at ``url`` (tables created if missing)."""

    def __init__(self, url: str, create: bool = True):
        from sqlalchemy.exc import ArgumentError, NoSuchModuleError, OperationalError
        self.url = engine_url(url)
        if not create and self.url.startswith("sqlite:///") and \
                not Path(self.url[len("sqlite:///"):]).is_file():
            raise InputError(f"{url}: no such results database; run raycal batch --db {url} first")
        try:
            self.engine = create_engine(self.url)
            if create:
                Base.metadata.create_all(self.engine)
            elif not inspect(self.engine).has_table(CameraResult.__tablename__):
                raise InputError(f"{url}: holds no raycal batch results (no table "
                                 f"{CameraResult.__tablename__}); run raycal batch --db {url} first")
        except ModuleNotFoundError as e:
            raise InputError(f"--db {url!r}: the database driver {e.name!r} is not installed "
                             "(pip install 'raycal[batch]' brings psycopg2 for PostgreSQL)") from None
        except (ArgumentError, NoSuchModuleError) as e:
            raise InputError(f"--db {url!r}: not a database URL ({e}); give a file path "
                             "(SQLite) or e.g. postgresql://user@host/dbname") from None
        except OperationalError as e:
            raise InputError(f"--db {url!r}: cannot open the database "
                             f"({' '.join(str(e.orig).split())})") from None

    def results(self) -> list[CameraResult]:
        with Session(self.engine, expire_on_commit=False) as s:
            return list(s.scalars(select(CameraResult).order_by(CameraResult.camera_id)))

    def get(self, camera_id: str) -> CameraResult | None:
        with Session(self.engine, expire_on_commit=False) as s:
            return s.get(CameraResult, camera_id)

    def record(self, row: dict) -> None:
        """Insert or replace one camera's result in one transaction."""
        data = {k: v for k, v in row.items() if k in COLUMNS}
        data.setdefault("finished_at", datetime.now(timezone.utc))
        with Session(self.engine) as s, s.begin():
            s.merge(CameraResult(**data))

    def close(self) -> None:
        self.engine.dispose()
