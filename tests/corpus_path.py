"""Where the usd-wg-assets corpus is: $USDSMITS_CORPUS, else ../shared/corpus next to the repository,
else /work/shared/corpus (the development machines). Tests that need it skip when none exists."""

import os

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CANDIDATES = [os.environ.get("USDSMITS_CORPUS", ""),
               os.path.join(os.path.dirname(_ROOT), "shared", "corpus", "usd-wg-assets"),
               "/work/shared/corpus/usd-wg-assets"]
CORPUS = next((p for p in _CANDIDATES if p and os.path.isdir(p)), _CANDIDATES[1])
