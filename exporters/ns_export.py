"""`ns-export` with IPENS's subcommands added, and the same command as `ipens-export`.

Stock nerfstudio's ns-export has no plugin hook, so this package installs an `ns-export`
of its own: every stock subcommand, unchanged, plus `ipens-instances` and `ipens-traits`.
Reinstalling nerfstudio restores nerfstudio's own `ns-export`; `ipens-export` keeps working.
"""

from __future__ import annotations

from typing import Union, get_args

import tyro
from nerfstudio.scripts import exporter as stock
from typing_extensions import Annotated

from ipens_plugin.exporters.ipens_exporters import ExportInstances, ExportTraits

_STOCK_SUBCOMMANDS = get_args(get_args(stock.Commands)[0])

Commands = tyro.conf.FlagConversionOff[
    Union[  # type: ignore[valid-type]
        _STOCK_SUBCOMMANDS
        + (
            Annotated[ExportInstances, tyro.conf.subcommand(name="ipens-instances")],
            Annotated[ExportTraits, tyro.conf.subcommand(name="ipens-traits")],
        )
    ]
]


def entrypoint() -> None:
    """Entry point of ns-export and ipens-export."""
    tyro.extras.set_accent_color("bright_yellow")
    tyro.cli(Commands).main()


if __name__ == "__main__":
    entrypoint()
