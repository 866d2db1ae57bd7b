"""Case data: the validated schema (:mod:`wadc.case.schema`) and the loader of bundled cases and case files."""

from wadc.case.loader import bundled_cases, case_from_dict, load_case

__all__ = ["bundled_cases", "case_from_dict", "load_case"]
