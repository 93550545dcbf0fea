"""The ground's live view in a browser: view state (`view`), replay (`replay`), the page's
requests (`commands`), and the aiohttp shell that serves it all (`server`)."""
