"""The privacy rule of the registry: no key naming a patient identifier is ever stored.

Every JSON payload (result, tags, detections, criteria) is searched at any depth before it is
written; a key such as PatientName, PatientID, ``(0010,0010)`` or AccessionNumber (case- and
separator-insensitive) raises :class:`PatientDataError` and the transaction rolls back. Values
are not searched: carmcheck never copies a patient field into a payload, and a value cannot be
told from a patient's name.
"""

from __future__ import annotations

import re
from typing import Any

from pydantic import BaseModel

from carmcheck.errors import RegistryError

__all__ = ["PatientDataError", "assert_no_patient_keys"]

# DICOM keywords of the Patient and Study identification modules, normalised (lower case, no
# separators). Any key beginning with "patient" is refused too, except the two below, which
# describe the image geometry rather than the person.
_PATIENT_KEYS = frozenset(
    k.lower()
    for k in (
        "OtherPatientIDs",
        "OtherPatientIDsSequence",
        "OtherPatientNames",
        "IssuerOfPatientID",
        "IssuerOfPatientIDQualifiersSequence",
        "TypeOfPatientID",
        "EthnicGroup",
        "MedicalRecordLocator",
        "MilitaryRank",
        "BranchOfService",
        "ResponsiblePerson",
        "ResponsiblePersonRole",
        "ResponsibleOrganization",
        "ReferringPhysicianName",
        "ReferringPhysicianAddress",
        "ReferringPhysicianTelephoneNumbers",
        "ReferringPhysicianIdentificationSequence",
        "PhysiciansOfRecord",
        "NameOfPhysiciansReadingStudy",
        "PerformingPhysicianName",
        "OperatorsName",
        "RequestingPhysician",
        "AccessionNumber",
        "StudyID",
        "StudyInstanceUID",
        "AdmissionID",
        "CountryOfResidence",
        "RegionOfResidence",
        "MedicalAlerts",
        "Allergies",
        "Occupation",
        "AdditionalPatientHistory",
        "PregnancyStatus",
        "LastMenstrualDate",
        "SmokingStatus",
    )
)
_PATIENT_PREFIX_ALLOWED = frozenset({"patientposition", "patientorientation"})
# a tag written as a number: group 0010 is the Patient module
_PATIENT_TAG = re.compile(r"^(?:x|0x)?0010[0-9a-f]{4}$")


class PatientDataError(RegistryError):
    """A payload handed to the registry carries a patient identifier; nothing was stored."""


def _normalise_key(key: str) -> str:
    return re.sub(r"[^0-9a-z]", "", key.lower())


def _is_patient_key(key: str) -> bool:
    k = _normalise_key(key)
    if k.startswith("patient") and k not in _PATIENT_PREFIX_ALLOWED:
        return True
    return k in _PATIENT_KEYS or bool(_PATIENT_TAG.match(k))


def assert_no_patient_keys(payload: Any, *, where: str = "payload") -> None:
    """Raise :class:`PatientDataError` if any mapping key, at any depth, names a patient field.

    Keys are compared case- and separator-insensitively (``PatientName``, ``patient_name``,
    ``PATIENT-NAME``, ``(0010,0010)`` are all refused). Lists and tuples are searched too.
    """
    stack: list[tuple[Any, str]] = [(payload, where)]
    while stack:
        obj, at = stack.pop()
        if isinstance(obj, BaseModel):
            obj = obj.model_dump()
        if isinstance(obj, dict):
            for key, value in obj.items():
                if isinstance(key, str) and _is_patient_key(key):
                    raise PatientDataError(
                        f"refusing to store patient identifier {key!r} (at {at}.{key}) in the "
                        "registry",
                        hint="this is a carmcheck bug, please report it; nothing was stored",
                    )
                stack.append((value, f"{at}.{key}"))
        elif isinstance(obj, (list, tuple)):
            stack.extend((v, f"{at}[{i}]") for i, v in enumerate(obj))
