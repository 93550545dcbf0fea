"""amqtt plugins of the embedded broker: users from a password file, and an ACL.

Loaded by amqtt from their dotted paths (`broker.amqtt_config`); only the broker's
process imports this module. Both are amqtt's own plugins with one addition each:

- `FleetAuthPlugin` is amqtt's `FileAuthPlugin` (``user:argon2-hash`` lines; no
  username, an unknown one or a wrong password: refused at CONNECT), and it refuses a
  CONNECT whose last will the user may not publish: amqtt publishes (and retains) a
  will without asking the topic plugins, so without this a read-only client could
  leave a retained "simulator offline" behind it by dropping its connection.
- `FleetTopicPlugin` is amqtt's `TopicAccessControlListPlugin` with a publish and a
  subscribe table per user (a user absent from a table may do none of it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from amqtt.plugins.authentication import FileAuthPlugin
from amqtt.plugins.topic_checking import TopicAccessControlListPlugin
from amqtt.session import Session


def acl_allows(acl: dict[str, list[str]], username: str | None, topic: str) -> bool:
    """Whether `acl` lets `username` act on `topic` (amqtt's own filter matching)."""
    return any(TopicAccessControlListPlugin.topic_ac(topic, allowed)
               for allowed in acl.get(username or "anonymous", []))


class FleetAuthPlugin(FileAuthPlugin):
    """amqtt's password-file authentication; a will outside the user's publish ACL is
    refused too."""

    async def authenticate(self, *, session: Session) -> bool | None:
        ok = await super().authenticate(session=session)
        if ok and session.will_flag and session.will_topic is not None:
            acl: dict[str, list[str]] = self._get_config_option("publish-acl", {})
            if not acl_allows(acl, session.username, session.will_topic):
                self.context.logger.info("%s: refused, last will on %s not permitted",
                                         session.username, session.will_topic)
                return False
        return ok

    @dataclass
    class Config:
        password_file: str | Path | None = None
        publish_acl: dict[str, list[str]] = field(default_factory=dict)


class FleetTopicPlugin(TopicAccessControlListPlugin):
    """amqtt's topic ACL, configured by a publish and a subscribe table."""

    @dataclass
    class Config:
        publish_acl: dict[str, list[str]] = field(default_factory=dict)
        subscribe_acl: dict[str, list[str]] = field(default_factory=dict)
