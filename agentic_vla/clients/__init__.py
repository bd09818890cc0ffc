"""Clients for model servers that the adaptation loop talks to (LLM decomposer, VLM critic)."""

from agentic_vla.clients.openai_compat import (ChatClient, ChatClientConfig, InvalidReplyError, ModelServerError,
                                               encode_png, extract_json, image_part, system_message, text_part,
                                               user_message)

__all__ = ["ChatClient", "ChatClientConfig", "InvalidReplyError", "ModelServerError", "encode_png", "extract_json",
           "image_part", "system_message", "text_part", "user_message"]
